"""Mamba mixers against PyTorch oracles: mambapy 1.2.0 ``MambaBlock`` (Mamba-1) and HF
transformers' ``Mamba2Mixer`` torch path (Mamba-2), weights loaded through the converter real
checkpoints take (``convert.load_torch_state``; gradients mapped back by ``torch_param_table``).

float64 traps handled here:
* mambapy computes ``A = -exp(A_log.float())`` and ``D.float()`` in float32 even in a float64
  module. All weights are drawn in float32 (so the float64 copies are exact), and the JAX side
  gets ``A_log = log(float64(exp_fp32(A_log)))``, which makes its float64 ``-exp(A_log)`` the
  oracle's float32 A (to 1 ulp). The gradients of A_log and D flow through those float32 casts in
  the oracle, so they are compared in the float32 test only.
* HF ``Mamba2Mixer`` casts to float32 inside its scan (``.float()``), so it is a float32 oracle
  only; float64 Mamba-2 parity uses the independent pure-torch recurrence below, which is itself
  checked against HF in float32.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mambaplace_jax.convert import load_torch_state, torch_param_table
from mambaplace_jax.nn.mamba import Mamba, Mamba2

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

TOL = {"float32": 1e-4, "float64": 1e-10}  # composite modules


def _randomize_torch(module, seed):
    """Perturb every parameter in float32 (so a later .double() copy is exact)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=torch.float32))


def _state_dict_np(module, dtype):
    return {k: v.detach().numpy().astype(dtype) for k, v in module.state_dict().items()}


def _jax_forward_and_grads(module, x, weight, mask=None):
    graphdef, state = nnx.split(module)

    def loss(s, x):
        y = nnx.merge(graphdef, s)(x, mask=mask)
        return jnp.sum(y * weight), y

    (_, y), (gs, gx) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(state, x)
    return y, gs, gx


def _torch_forward_and_grads(module, x, weight):
    module.zero_grad()
    xt = torch.tensor(x, requires_grad=True)
    y = module(xt)
    (y * torch.tensor(weight)).sum().backward()
    grads = {k: p.grad.numpy() for k, p in module.named_parameters()}
    return y.detach().numpy(), grads, xt.grad.numpy()


def _load(module, state_dict):
    """Strictly, keeping the state dict's dtype (float64 oracles give float64 parameters)."""
    dtype = next(iter(state_dict.values())).dtype
    return load_torch_state(module, state_dict, dtype=dtype)


def _compare_grads(module, torch_grads, jax_grads, tol, skip=()):
    table = torch_param_table(module)
    assert set(table) == set(torch_grads)
    for name, (path, transform) in table.items():
        if name in skip:
            continue
        g = jax_grads
        for attr in path:
            g = g[attr]
        want = transform(torch_grads[name]) if transform is not None else torch_grads[name]
        np.testing.assert_allclose(g[...], want, rtol=tol, atol=tol, err_msg=name)


# ----------------------------------------------------------------------------- Mamba-1


def _mambapy_block(dtype, pscan):
    from mambapy.mamba import MambaBlock, MambaConfig

    cfg = MambaConfig(d_model=16, n_layers=1, d_state=8, d_conv=4, expand_factor=2, pscan=pscan)
    block = MambaBlock(cfg)
    _randomize_torch(block, 0)
    if dtype == "float64":
        block = block.double()
    return block.eval()


def _ours_from_mambapy(block, dtype):
    m = Mamba(16, d_state=8, d_conv=4, expand=2, scan_mode="sequential", rngs=nnx.Rngs(0))
    sd = _state_dict_np(block, dtype)
    if dtype == "float64":  # the oracle's float32 A, see the module docstring
        sd["A_log"] = torch.exp(block.A_log.detach().float()).double().log().numpy()
    return _load(m, sd)


@pytest.mark.parametrize("dtype,pscan", [("float32", True), ("float32", False), ("float64", False)])
def test_mamba_matches_mambapy(dtype, pscan):
    block = _mambapy_block(dtype, pscan)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 13, 16)).astype(dtype)  # L=13: not a power of two (pscan pads)
    w = rng.normal(size=(2, 13, 16)).astype(dtype)
    with jax.enable_x64(dtype == "float64"):
        m = _ours_from_mambapy(block, dtype)
        y, gs, gx = _jax_forward_and_grads(m, jnp.asarray(x), jnp.asarray(w))
        assert y.dtype == dtype
    y_t, g_t, gx_t = _torch_forward_and_grads(block, x, w)
    tol = TOL[dtype]
    np.testing.assert_allclose(y, y_t, rtol=tol, atol=tol)
    np.testing.assert_allclose(gx, gx_t, rtol=tol, atol=tol)
    _compare_grads(m, g_t, gs, tol, skip=("A_log", "D") if dtype == "float64" else ())


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_mamba_step_matches_mambapy_step(dtype):
    block = _mambapy_block(dtype, pscan=False)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 7, 16)).astype(dtype)
    tdt = torch.float64 if dtype == "float64" else torch.float32
    with jax.enable_x64(dtype == "float64"):
        m = _ours_from_mambapy(block, dtype)
        step = nnx.jit(lambda m, x_t, c: m.step(x_t, c))
        cache = m.init_cache(2, dtype=dtype)
        t_cache = (torch.zeros(2, 32, 8, dtype=tdt), torch.zeros(2, 32, 3, dtype=tdt))  # (h, inputs)
        tol = TOL[dtype]
        for t in range(x.shape[1]):
            y, cache = step(m, jnp.asarray(x[:, t]), cache)
            with torch.no_grad():
                y_t, t_cache = block.step(torch.tensor(x[:, t]), t_cache)
            np.testing.assert_allclose(y, y_t.numpy(), rtol=tol, atol=tol)
        np.testing.assert_allclose(cache[1], t_cache[0].numpy(), rtol=tol, atol=tol)
        np.testing.assert_allclose(cache[0], t_cache[1].numpy().transpose(0, 2, 1), rtol=tol, atol=tol)


# ----------------------------------------------------------------------------- Mamba-2


def _hf_mixer(ngroups):
    from transformers import Mamba2Config
    from transformers.models.mamba2.modeling_mamba2 import Mamba2Mixer

    cfg = Mamba2Config(
        hidden_size=16,
        num_heads=4,
        head_dim=8,
        expand=2,
        state_size=8,
        n_groups=ngroups,
        conv_kernel=4,
        chunk_size=8,  # L=13 below: two chunks, the second padded
        num_hidden_layers=1,
        vocab_size=32,
    )
    mixer = Mamba2Mixer(cfg, layer_idx=0)
    # The gated norm matches the MambaPlace release (mamba_ssm Mamba2, norm_before_gate=False):
    # gate before normalising, one group per ngroup, eps 1e-5.
    assert mixer.norm.variance_epsilon == 1e-5 and mixer.norm.group_size == 16 * 2 // ngroups
    _randomize_torch(mixer, 1)
    return mixer.eval()


def _ours_mamba2(ngroups, sd):
    m = Mamba2(16, d_state=8, d_conv=4, expand=2, headdim=8, ngroups=ngroups, scan_mode="sequential", rngs=nnx.Rngs(0))
    return _load(m, sd)


def _mamba2_torch_reference(p, u, ngroups, headdim=8, d_state=8, eps=1e-5):
    """Mamba-2 mixer re-stated from mamba_ssm's semantics as a plain loop (any float dtype)."""
    F = torch.nn.functional
    batch, length, _ = u.shape
    nheads = p["A_log"].shape[0]
    d_inner = nheads * headdim
    conv_dim = p["conv1d.weight"].shape[0]
    z, xbc, dt = (u @ p["in_proj.weight"].T).split([d_inner, conv_dim, nheads], dim=-1)
    xbc = F.conv1d(xbc.transpose(1, 2), p["conv1d.weight"], p["conv1d.bias"], padding=3, groups=conv_dim)
    xbc = F.silu(xbc[..., :length].transpose(1, 2))
    x, B, C = xbc.split([d_inner, ngroups * d_state, ngroups * d_state], dim=-1)
    x = x.reshape(batch, length, nheads, headdim)
    B = B.reshape(batch, length, ngroups, d_state).repeat_interleave(nheads // ngroups, dim=2)
    C = C.reshape(batch, length, ngroups, d_state).repeat_interleave(nheads // ngroups, dim=2)
    dt = F.softplus(dt + p["dt_bias"])
    A = -torch.exp(p["A_log"])
    h = torch.zeros(batch, nheads, headdim, d_state, dtype=u.dtype)
    ys = []
    for t in range(length):
        h = torch.exp(dt[:, t] * A)[..., None, None] * h + (dt[:, t, :, None] * x[:, t])[..., None] * B[:, t, :, None, :]
        ys.append(torch.einsum("bhpn,bhn->bhp", h, C[:, t]) + p["D"][:, None] * x[:, t])
    y = torch.stack(ys, 1).reshape(batch, length, d_inner) * F.silu(z)
    g = y.reshape(batch, length, ngroups, -1)
    y = (g * torch.rsqrt(g.pow(2).mean(-1, keepdim=True) + eps)).reshape(y.shape) * p["norm.weight"]
    return y @ p["out_proj.weight"].T


@pytest.mark.parametrize("ngroups", [1, 2])
def test_mamba2_matches_hf_mixer_float32(ngroups):
    mixer = _hf_mixer(ngroups)
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2, 13, 16)).astype(np.float32)
    w = rng.normal(size=(2, 13, 16)).astype(np.float32)
    m = _ours_mamba2(ngroups, _state_dict_np(mixer, np.float32))
    y, gs, gx = _jax_forward_and_grads(m, jnp.asarray(x), jnp.asarray(w))
    y_t, g_t, gx_t = _torch_forward_and_grads(mixer, x, w)
    tol = TOL["float32"]
    np.testing.assert_allclose(y, y_t, rtol=tol, atol=tol)
    np.testing.assert_allclose(gx, gx_t, rtol=tol, atol=tol)
    _compare_grads(m, g_t, gs, tol)
    # The float64 oracle below agrees with HF in float32, so it is trustworthy.
    p = {k: v.detach() for k, v in mixer.state_dict().items()}
    np.testing.assert_allclose(_mamba2_torch_reference(p, torch.tensor(x), ngroups).numpy(), y_t, rtol=tol, atol=tol)


@pytest.mark.parametrize("mode", ["sequential", "associative"])
def test_mamba2_matches_torch_recurrence_float64(mode):
    ngroups = 2
    mixer = _hf_mixer(ngroups).double()
    p = {k: v.detach() for k, v in mixer.state_dict().items()}
    x = np.random.default_rng(3).normal(size=(2, 13, 16))
    want = _mamba2_torch_reference(p, torch.tensor(x), ngroups).numpy()
    with jax.enable_x64(True):
        m = _ours_mamba2(ngroups, _state_dict_np(mixer, np.float64))
        m.scan_mode = mode
        graphdef, state = nnx.split(m)
        y = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))(state, jnp.asarray(x))
        assert y.dtype == np.float64
    np.testing.assert_allclose(y, want, rtol=TOL["float64"], atol=TOL["float64"])
