"""Attention, transformer layers and MLP+BatchNorm vs PyTorch (torch.nn and a get_mlp re-statement).

Weights travel torch -> JAX through `mambaplace_jax.convert.load_torch_state` (strict), so these
tests also prove the converter's tables for these layers.
"""

import numpy as np
import pytest

import jax
import jax.numpy as jnp
from flax import nnx

from mambaplace_jax.convert import load_torch_state, torch_state_dict
from mambaplace_jax.nn.attention import (
    MultiheadAttention,
    TransformerDecoderLayer,
    TransformerEncoderLayer,
)
from mambaplace_jax.nn.mlp import MLP

pytestmark = pytest.mark.torch
torch = pytest.importorskip("torch")
nn = torch.nn

B, L, S, D, H, FF = 3, 5, 7, 16, 4, 32


def sd(module):
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def to_t(x, dtype=torch.float32):
    return torch.from_numpy(np.asarray(x)).to(dtype)


def seq_first(x):
    """(B, L, D) numpy -> (L, B, D) torch tensor, as the originals feed torch.nn layers."""
    return torch.from_numpy(np.ascontiguousarray(np.swapaxes(x, 0, 1)))  # keeps the dtype


def padding_masks():
    """Valid-key mask (B, S): one row full, one partly padded, one with a single valid key."""
    valid = np.ones((B, S), bool)
    valid[1, 4:] = False
    valid[2, 1:] = False
    return valid


def close(a, b, tol):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


# ----------------------------------------------------------------------------- attention


@pytest.mark.parametrize("masked", [False, True])
def test_mha_matches_torch(masked):
    torch.manual_seed(0)
    ref = nn.MultiheadAttention(D, H).eval()
    with torch.no_grad():  # non-zero biases so the bias mapping is exercised
        ref.in_proj_bias.normal_()
        ref.out_proj.bias.normal_()
    ours = load_torch_state(MultiheadAttention(D, H, rngs=nnx.Rngs(1)), sd(ref))
    r = np.random.default_rng(0)
    q = r.standard_normal((B, L, D)).astype(np.float32)
    kv = r.standard_normal((B, S, D)).astype(np.float32)
    valid = padding_masks() if masked else None
    with torch.no_grad():
        want, _ = ref(
            to_t(q.swapaxes(0, 1)),
            to_t(kv.swapaxes(0, 1)),
            to_t(kv.swapaxes(0, 1)),
            key_padding_mask=None if valid is None else torch.from_numpy(~valid),
        )
    got = ours(q, kv, kv, key_padding_mask=valid)
    assert got.shape == (B, L, D)
    close(got, want.numpy().swapaxes(0, 1), 1e-5)


def test_mha_fully_masked_row_is_finite():
    ours = MultiheadAttention(D, H, rngs=nnx.Rngs(0))
    ours.out_proj.bias.set_value(jnp.arange(D, dtype=jnp.float32))
    r = np.random.default_rng(1)
    q = r.standard_normal((B, L, D)).astype(np.float32)
    kv = r.standard_normal((B, S, D)).astype(np.float32)
    valid = np.ones((B, S), bool)
    valid[0] = False
    out = np.asarray(ours(q, kv, kv, key_padding_mask=valid))
    assert np.isfinite(out).all()
    close(out[0], np.broadcast_to(np.arange(D), (L, D)), 0)  # zero attention -> out_proj.bias
    # Other rows are unaffected by row 0's mask.
    close(out[1:], ours(q[1:], kv[1:], kv[1:]), 1e-6)


def test_mha_attn_mask_causal_matches_torch():
    torch.manual_seed(2)
    ref = nn.MultiheadAttention(D, H).eval()
    ours = load_torch_state(MultiheadAttention(D, H, rngs=nnx.Rngs(1)), sd(ref))
    x = np.random.default_rng(2).standard_normal((B, L, D)).astype(np.float32)
    allowed = np.tril(np.ones((L, L), bool))
    with torch.no_grad():
        xt = to_t(x.swapaxes(0, 1))
        want, _ = ref(xt, xt, xt, attn_mask=torch.from_numpy(~allowed))
    close(ours(x, x, x, attn_mask=allowed), want.numpy().swapaxes(0, 1), 1e-5)


def test_mha_dropout_needs_rng_and_is_keyed():
    ours = MultiheadAttention(D, H, dropout=0.5, rngs=nnx.Rngs(0))
    x = np.random.default_rng(3).standard_normal((B, L, D)).astype(np.float32)
    with pytest.raises(ValueError, match="rng"):
        ours(x, x, x, train=True)
    k = jax.random.key(0)
    a = ours(x, x, x, train=True, rng=k)
    close(a, ours(x, x, x, train=True, rng=k), 0)
    assert not np.allclose(a, ours(x, x, x))  # eval: no dropout
    assert not np.allclose(a, ours(x, x, x, train=True, rng=jax.random.key(1)))


# ----------------------------------------------------------------------------- transformer layers


def _encoder_pair(seed):
    torch.manual_seed(seed)
    ref = nn.TransformerEncoderLayer(D, H, dim_feedforward=FF).eval()  # dropout 0.1, post-norm
    with torch.no_grad():
        for name, p in ref.named_parameters():
            if name.startswith("norm"):
                p.add_(0.1 * torch.randn_like(p))  # move LayerNorm off its identity init
    ours = load_torch_state(TransformerEncoderLayer(D, H, FF, rngs=nnx.Rngs(0)), sd(ref))
    return ref, ours


@pytest.mark.parametrize("masked", [False, True])
def test_encoder_layer_matches_torch(masked):
    ref, ours = _encoder_pair(3)
    x = np.random.default_rng(4).standard_normal((B, S, D)).astype(np.float32)
    valid = padding_masks() if masked else None
    with torch.no_grad():
        want = ref(
            seq_first(x), src_key_padding_mask=None if valid is None else torch.from_numpy(~valid)
        )
    close(ours(x, key_padding_mask=valid), want.numpy().swapaxes(0, 1), 1e-5)


@pytest.mark.parametrize("masked", [False, True])
def test_decoder_layer_matches_torch(masked):
    torch.manual_seed(5)
    ref = nn.TransformerDecoderLayer(D, H, dim_feedforward=FF).eval()
    with torch.no_grad():
        for name, p in ref.named_parameters():
            if name.startswith("norm") or name.endswith("bias"):
                p.add_(0.1 * torch.randn_like(p))
    ours = load_torch_state(TransformerDecoderLayer(D, H, FF, rngs=nnx.Rngs(0)), sd(ref))
    r = np.random.default_rng(6)
    tgt = r.standard_normal((B, L, D)).astype(np.float32)
    mem = r.standard_normal((B, S, D)).astype(np.float32)
    valid = padding_masks() if masked else None
    with torch.no_grad():
        want = ref(
            seq_first(tgt),
            seq_first(mem),
            memory_key_padding_mask=None if valid is None else torch.from_numpy(~valid),
        )
    got = ours(tgt, mem, memory_key_padding_mask=valid)
    close(got, want.numpy().swapaxes(0, 1), 1e-5)


def test_transformer_layers_float64():
    ref, _ = _encoder_pair(7)
    ref = ref.double()
    torch.manual_seed(8)
    dec = nn.TransformerDecoderLayer(D, H, dim_feedforward=FF).double().eval()
    r = np.random.default_rng(8)
    x = r.standard_normal((B, L, D))
    mem = r.standard_normal((B, S, D))
    with torch.no_grad():
        want_enc = ref(seq_first(x)).numpy().swapaxes(0, 1)
        want_dec = dec(seq_first(x), seq_first(mem)).numpy().swapaxes(0, 1)
    with jax.enable_x64(True):
        enc = load_torch_state(
            TransformerEncoderLayer(D, H, FF, rngs=nnx.Rngs(0)), sd(ref), dtype=jnp.float64
        )
        ours_dec = load_torch_state(
            TransformerDecoderLayer(D, H, FF, rngs=nnx.Rngs(0)), sd(dec), dtype=jnp.float64
        )
        got_enc = enc(jnp.asarray(x))
        got_dec = ours_dec(jnp.asarray(x), jnp.asarray(mem))
        assert got_enc.dtype == jnp.float64
        close(got_enc, want_enc, 1e-10)
        close(got_dec, want_dec, 1e-10)


def test_encoder_layer_train_dropout_keyed():
    _, ours = _encoder_pair(9)
    x = np.random.default_rng(9).standard_normal((B, L, D)).astype(np.float32)
    with pytest.raises(ValueError, match="rng"):
        ours(x, train=True)
    k = jax.random.key(3)
    a = ours(x, train=True, rng=k)
    close(a, ours(x, train=True, rng=k), 0)
    assert not np.allclose(a, ours(x))


# ----------------------------------------------------------------------------- MLP + BatchNorm


def get_mlp_ref(channels, final_relu):
    """The originals' get_mlp (final_relu=True) / get_mlp2 (False), re-stated once for the
    parity tests and the benchmark (``benchmarks/torch_models.py``)."""
    from benchmarks.torch_models import get_mlp

    return get_mlp(channels, final_relu)


CHANNELS = [6, 12, 8]


@pytest.mark.parametrize("final_relu", [True, False])
def test_mlp_eval_matches_torch(final_relu):
    torch.manual_seed(10)
    ref = get_mlp_ref(CHANNELS, final_relu)
    with torch.no_grad():  # non-trivial running stats and affine parameters
        for m in ref.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2.0)
                m.weight.normal_()
                m.bias.normal_()
    ref.eval()
    ours = load_torch_state(MLP(CHANNELS, final_relu=final_relu, rngs=nnx.Rngs(0)), sd(ref))
    x = np.random.default_rng(10).standard_normal((20, CHANNELS[0])).astype(np.float32)
    with torch.no_grad():
        want = ref(to_t(x)).numpy()
    got = ours(x)
    close(got, want, 1e-5)
    assert (np.asarray(got) < 0).any() != final_relu  # get_mlp2's last block can go negative
    # Leading axes are flattened: (2, 10, C) gives the same rows.
    close(ours(x.reshape(2, 10, -1)).reshape(20, -1), want, 1e-5)


@pytest.mark.parametrize("final_relu", [True, False])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_mlp_train_matches_torch_incl_running_stats(final_relu, dtype):
    tol = 1e-5 if dtype == "float32" else 1e-10
    tdt = torch.float32 if dtype == "float32" else torch.float64
    torch.manual_seed(11)
    ref = get_mlp_ref(CHANNELS, final_relu).to(tdt).train()
    r = np.random.default_rng(11)
    batches = [3.0 * r.standard_normal((9, CHANNELS[0])) + 1.0 for _ in range(3)]
    with jax.enable_x64(dtype == "float64"):
        ours = load_torch_state(
            MLP(CHANNELS, final_relu=final_relu, rngs=nnx.Rngs(0)), sd(ref), dtype=jnp.dtype(dtype)
        )
        for xb in batches:
            with torch.no_grad():
                want = ref(to_t(xb, tdt)).numpy()
            close(ours(jnp.asarray(xb, dtype), train=True), want, tol)
        got_sd = torch_state_dict(ours)
        for key, val in sd(ref).items():
            if key.endswith("num_batches_tracked"):
                continue
            close(got_sd[key], val, tol)
        # Eval after training uses the updated running stats, as torch does.
        ref.eval()
        with torch.no_grad():
            want = ref(to_t(batches[0], tdt)).numpy()
        close(ours(jnp.asarray(batches[0], dtype)), want, tol)


def test_mlp_train_mask_ignores_padded_rows():
    """Masked train-mode statistics equal torch's on the valid rows only."""
    torch.manual_seed(12)
    ref = get_mlp_ref(CHANNELS, False).train()
    ours = load_torch_state(MLP(CHANNELS, final_relu=False, rngs=nnx.Rngs(0)), sd(ref))
    r = np.random.default_rng(12)
    x = r.standard_normal((2, 6, CHANNELS[0])).astype(np.float32)
    valid = np.ones((2, 6), bool)
    valid[0, 4:] = False
    valid[1, 2:] = False
    x[~valid] = 1e3  # padding garbage that would wreck the statistics
    with torch.no_grad():
        want = ref(to_t(x[valid])).numpy()
    got = np.asarray(ours(x, mask=valid, train=True))
    close(got[valid], want, 1e-5)
    assert np.isfinite(got).all()
    got_sd = torch_state_dict(ours)
    for key, val in sd(ref).items():
        if "running" in key:
            close(got_sd[key], val, 1e-5)


def test_mlp_jit_functional_step_updates_batch_stats():
    """Under split/merge + jax.jit the running stats come back through nnx.state."""
    torch.manual_seed(13)
    ref = get_mlp_ref(CHANNELS, True).train()
    model = load_torch_state(MLP(CHANNELS, final_relu=True, rngs=nnx.Rngs(0)), sd(ref))
    graphdef, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)

    @jax.jit
    def step(params, stats, x):
        m = nnx.merge(graphdef, params, stats)
        y = m(x, train=True)
        return y, nnx.state(m, nnx.BatchStat)

    x = np.random.default_rng(13).standard_normal((10, CHANNELS[0])).astype(np.float32)
    y, stats = step(params, stats, x)
    with torch.no_grad():
        want = ref(to_t(x)).numpy()
    close(y, want, 1e-5)
    got_sd = torch_state_dict(nnx.merge(graphdef, params, stats))
    close(got_sd["1.1.running_var"], sd(ref)["1.1.running_var"], 1e-5)
