"""The models vs PyTorch re-statements (``benchmarks/torch_models.py``).

1. Text2Loc coarse and fine vs an independent pure-torch re-statement of the reference
   (``Coarse`` / ``Fine`` there): Text2Loc's ``CellRetrievalNetwork`` / ``CrossMatch`` forward
   (docs/reference.md, B.1, B.2, B.4, B.5) with torch.nn layers, sequence-first as the originals,
   from the cached T5 features on (T5 itself is not part of the checkpoints). Its state_dict is
   loaded into our models through ``mambaplace_jax.convert`` with the family's rename / ignore
   tables, strictly. PointNet++ follows the CUDA rules (first 32 radius neighbours in index order,
   the PointConv self-loop quirk) with FPS starting at point 0; point counts are small to keep it
   fast. Eval mode, reference_quirks=True, fp32, tolerance 1e-4 (composite modules).
2. Every family (text2loc, mambaplace, mambaplace_release) and stage vs the dense torch models the
   train-step benchmark times (``torch_model``: torch.nn transformer layers, mambapy Mamba-1, HF
   Mamba2Mixer, batched PointNet++), loaded the same way: eval-mode outputs, and train-mode loss,
   gradients and BatchNorm statistics with dropout 0 (so the benchmark provably times the same
   math). reference_quirks=False (the training default), fp32, 1e-4.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
nn = torch.nn

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from benchmarks import torch_models as tm  # noqa: E402
from benchmarks.torch_models import Coarse, Fine, randomize  # noqa: E402
from mambaplace_jax.config import base_config  # noqa: E402
from mambaplace_jax.convert import load_torch_state, torch_param_table  # noqa: E402
from mambaplace_jax.models import ModelConfig, build_model, conversion_kwargs  # noqa: E402

pytestmark = pytest.mark.torch

QUIRKS = True
W, D, HEADS, P = 32, 32, 4, 8  # T5 width, embed dim, heads, points per object
assert (W, HEADS) == (tm.W, tm.HEADS)


# ----------------------------------------------------------------------------- helpers


def jax_model(stage):
    c = base_config("text2loc", "tiny")
    m = c.model
    m.reference_quirks = QUIRKS
    m.class_embed = False  # the reference default: PointNet++ class features
    m.coarse_embed_dim = m.fine_embed_dim = D
    m.cell.ff_dim, m.fine.ff_dim = 2 * D, 4 * D
    m.text.backbone, m.text.word_dim = "t5", W
    m.text.intra_heads = m.text.inter_heads = m.cell.heads = m.fine.heads = HEADS
    cfg = ModelConfig.from_config(m)
    return cfg, build_model(cfg, stage, rngs=nnx.Rngs(0))


def load(model, cfg, stage, torch_module):
    sd = {k: v.detach().numpy() for k, v in torch_module.state_dict().items()}
    assert any(k.startswith("object_encoder.class_embedding") for k in sd)
    load_torch_state(model, sd, **conversion_kwargs(cfg, stage))  # strict


def cells_data(counts, seed):
    r = np.random.default_rng(seed)
    cells = []
    for n in counts:
        centre = r.uniform(0.1, 0.9, (n, 1, 3))
        spread = r.choice([0.05, 0.2], size=(n, 1, 1))
        xyz = (centre + spread * r.uniform(-1, 1, (n, P, 3))).astype(np.float32)
        rgb = r.uniform(0, 1, (n, P, 3)).astype(np.float32)
        cells.append(dict(xyz=xyz, rgb=rgb, color=rgb.mean(1), center=xyz.mean(1),
                          num=r.integers(20, 5000, n).astype(np.float32)))
    return cells


def batch_from(cells, m, t5):
    """Our batch format: cells padded to m slots (garbage in the padding)."""
    b = len(cells)
    out = dict(xyz=np.full((b, m, P, 3), 0.5, np.float32), rgb=np.zeros((b, m, P, 3), np.float32),
               object_mask=np.zeros((b, m), bool), object_color=np.full((b, m, 3), 0.3, np.float32),
               object_center=np.full((b, m, 3), 0.7, np.float32), object_num_points=np.full((b, m), 99.0, np.float32))
    for i, c in enumerate(cells):
        n = len(c["num"])
        out["xyz"][i, :n], out["rgb"][i, :n] = c["xyz"], c["rgb"]
        out["object_color"][i, :n], out["object_center"][i, :n] = c["color"], c["center"]
        out["object_num_points"][i, :n], out["object_mask"][i, :n] = c["num"], True
    out = {k: jnp.asarray(v) for k, v in out.items()}
    out["hint_t5"] = jnp.asarray(t5.reshape(b, 6, t5.shape[1], W))
    # The reference has no padding mask (pad tokens take part); with reference_quirks ours ignores it.
    out["hint_t5_mask"] = jnp.asarray(np.arange(t5.shape[1]) < np.random.default_rng(0).integers(
        2, t5.shape[1] + 1, (b, 6, 1)))
    out["valid"] = jnp.ones((b,), bool)
    return out


def torch_cells(cells):
    return [{k: torch.tensor(v) for k, v in c.items()} for c in cells]


def run(model, method, batch):
    graphdef, state = nnx.split(model)
    return jax.jit(lambda s, b: getattr(nnx.merge(graphdef, s), method)(b))(state, batch)


# ----------------------------------------------------------------------------- tests


def test_text2loc_coarse_matches_torch_reference():
    torch.manual_seed(0)
    ref = randomize(Coarse(D), 1)
    cfg, model = jax_model("coarse")
    load(model, cfg, "coarse", ref)
    cells = cells_data([4, 2, 5], seed=2)
    t5 = np.random.default_rng(3).normal(size=(3 * 6, 7, W)).astype(np.float32)
    batch = batch_from(cells, 6, t5)
    with torch.no_grad():
        want_text = ref.encode_text(torch.tensor(t5), 3).numpy()
        want_cells = ref.encode_objects(torch_cells(cells)).numpy()
    np.testing.assert_allclose(run(model, "encode_text", batch), want_text, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(run(model, "encode_cells", batch), want_cells, rtol=1e-4, atol=1e-4)


def test_text2loc_fine_matches_torch_reference():
    torch.manual_seed(4)
    ref = randomize(Fine(D), 5)
    cfg, model = jax_model("fine")
    load(model, cfg, "fine", ref)
    cells = cells_data([5, 5, 5], seed=6)  # the reference pads every cell to the same count
    t5 = np.random.default_rng(7).normal(size=(3 * 6, 6, W)).astype(np.float32)
    batch = batch_from(cells, 5, t5)
    batch["object_mask"] = batch["object_mask"].at[:, 4].set(False)  # quirks: still an object ("pad")
    with torch.no_grad():
        want = ref(torch_cells(cells), torch.tensor(t5)).numpy()
    np.testing.assert_allclose(run(model, "__call__", batch), want, rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------- dense torch models

FAMILIES = ("text2loc", "mambaplace", "mambaplace_release")
VOCAB = 40
DENSE_P = 16  # points per object (PointNet++ stages: 16 -> 8 -> 4 -> 2)


def dense_cfg(family, *, class_embed=False, backbone="embedding", dropout=0.1, fps_start="random"):
    m = base_config(family, "tiny").model
    m.class_embed, m.text.backbone, m.dropout = class_embed, backbone, dropout
    m.pointnet.fps_start = fps_start
    return ModelConfig.from_config(m, vocab_size=VOCAB)


def dense_pair(cfg, stage, seed):
    """(torch model, our model with its weights loaded strictly through convert)."""
    torch.manual_seed(seed)
    ref = randomize(tm.torch_model(cfg, stage), seed)
    g = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():  # move every weight off its init (Mamba A_log / D / dt included)
        for p in ref.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    model = build_model(cfg, stage, rngs=nnx.Rngs(0))
    load_torch_state(model, tm.state_dict_numpy(ref), **conversion_kwargs(cfg, stage))  # strict
    return ref, model


def jax_batch(batch):
    return {k: jnp.asarray(v) for k, v in batch.items()}


@pytest.mark.parametrize("stage", ["coarse", "fine"])
@pytest.mark.parametrize("family", FAMILIES)
def test_dense_torch_model_matches_ours_eval(family, stage):
    cfg = dense_cfg(family)
    ref, model = dense_pair(cfg, stage, seed=11)
    batch = tm.random_batch(cfg, stage, 3, num_points=DENSE_P, seed=12, invalid_last=True)
    tb = tm.to_torch_batch(batch)
    with torch.no_grad():
        want = ref(tb)
    want = want if isinstance(want, tuple) else (want,)
    got = run(model, "__call__", jax_batch(batch))
    got = got if isinstance(got, tuple) else (got,)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-4)


def test_dense_torch_model_matches_ours_t5_features():
    cfg = dense_cfg("text2loc", class_embed=True, backbone="t5")
    ref, model = dense_pair(cfg, "coarse", seed=13)
    batch = tm.random_batch(cfg, "coarse", 3, num_points=4, t5_len=7, seed=14)
    with torch.no_grad():
        want = ref(tm.to_torch_batch(batch))
    got = run(model, "__call__", jax_batch(batch))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-4)


def _train_loss_and_grads(cfg, stage, ref, model, batch):
    """Loss, grads and BatchNorm statistics after one train-mode forward, torch and ours."""
    from mambaplace_jax.models import merge, split_model
    from mambaplace_jax.train import losses

    tb = tm.to_torch_batch(batch)
    ref.train()
    ref.zero_grad()
    if stage == "coarse":
        loss_t = tm.coarse_loss(*ref(tb), tb["valid"], 0.1)
    else:
        loss_t = tm.fine_loss(ref(tb), tb["pose_xy"], tb["valid"], 5.0)
    loss_t.backward()
    grads_t = {k: p.grad.numpy() for k, p in ref.named_parameters() if p.grad is not None}
    stats_t = {k: v.numpy() for k, v in ref.state_dict().items() if k.endswith("running_var")}

    graphdef, params, rest = split_model(model)
    jb = jax_batch(batch)

    def loss_fn(params):
        m = merge(graphdef, params, rest)
        if stage == "coarse":
            text, cells = m(jb, train=True, rng=jax.random.key(0))
            loss = losses.contrastive_loss(text, cells, jb["valid"], 0.1)
        else:
            loss = losses.offset_loss(m(jb, train=True, rng=jax.random.key(0)), jb["pose_xy"], jb["valid"], 5.0)
        return loss, nnx.state(m, nnx.Not(nnx.Param))

    (loss, new_rest), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(params)
    return (float(loss_t.detach()), grads_t, stats_t), (float(loss), grads, new_rest)


def _lookup(tree, path):
    for a in path:
        tree = tree[a]
    return np.asarray(tree[...])


@pytest.mark.parametrize("stage", ["coarse", "fine"])
@pytest.mark.parametrize("family", FAMILIES)
def test_dense_torch_model_matches_ours_train(family, stage):
    """Train mode, dropout 0, FPS from point 0: the loss, every gradient and every BatchNorm
    running variance after the step agree (class features from PointNet++ in the coarse stage,
    from the label embedding in the fine stage, to keep the test short)."""
    cfg = dense_cfg(family, class_embed=stage == "fine", dropout=0.0, fps_start="first")
    ref, model = dense_pair(cfg, stage, seed=21)
    table = torch_param_table(model)
    batch = tm.random_batch(cfg, stage, 4, num_points=DENSE_P, seed=22, invalid_last=True)
    (loss_t, grads_t, stats_t), (loss, grads, rest) = _train_loss_and_grads(cfg, stage, ref, model, batch)
    np.testing.assert_allclose(loss, loss_t, rtol=1e-4, atol=1e-4)
    assert grads_t
    for name, g in grads_t.items():
        path, transform = table[name]
        want = transform(g) if transform is not None else g
        np.testing.assert_allclose(_lookup(grads, path), want, rtol=1e-4, atol=1e-4, err_msg=name)
    assert stats_t
    for name, v in stats_t.items():
        path, _ = table[name]
        np.testing.assert_allclose(_lookup(rest, path), v, rtol=1e-4, atol=1e-4, err_msg=name)
