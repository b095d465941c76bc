"""Models: shapes, L2 norms, mask invariance, jit, BatchNorm / dropout behaviour (no torch)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mambaplace_jax.config import base_config
from mambaplace_jax.convert import torch_param_table
from mambaplace_jax.models import (TORCH_RENAMES, ModelConfig, PointNetConfig, build_model,
                                   conversion_kwargs)

FAMILIES = ("text2loc", "mambaplace", "mambaplace_release")
B, M, P, T, V = 4, 6, 8, 5, 20


def make_cfg(family, quirks=False, pointnet=False, **model_overrides):
    c = base_config(family, "tiny")
    c.model.reference_quirks = quirks
    c.model.class_embed = False  # the reference default: the class feature from PointNet++
    # PointNet++ is full width whatever the size and dominates compile time; only the text2loc
    # coarse model runs it here (which covers its mask handling inside the object encoder).
    if not pointnet:
        c.model.object_features = ("color", "position", "num")
    for k, v in model_overrides.items():
        c.model[k] = v
    return ModelConfig.from_config(c.model, vocab_size=V)


def make_batch(seed=0, m=M):
    """A batch of the documented format: sample 3 is padding (valid False)."""
    r = np.random.default_rng(seed)
    om = np.ones((B, m), bool)
    om[0, 4:] = False
    om[1, 2:] = False
    hm = np.ones((B, 6, T), bool)
    hm[:, :, 3:] = False
    hm[0, 2, 2:] = False
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return dict(
        hint_ids=jnp.asarray(r.integers(2, V, (B, 6, T)), jnp.int32),
        hint_mask=jnp.asarray(hm),
        hint_sentence_ids=jnp.asarray(r.integers(0, 100, (B, 6)), jnp.int32),
        xyz=f32(r.uniform(0, 1, (B, m, P, 3))),
        rgb=f32(r.uniform(0, 1, (B, m, P, 3))),
        object_mask=jnp.asarray(om),
        object_center=f32(r.uniform(0, 1, (B, m, 3))),
        object_color=f32(r.uniform(0, 1, (B, m, 3))),
        object_num_points=f32(r.integers(10, 4000, (B, m))),
        object_label=jnp.asarray(r.integers(0, 22, (B, m)), jnp.int32),
        object_color_label=jnp.asarray(r.integers(0, 8, (B, m)), jnp.int32),
        valid=jnp.asarray([True, True, True, False]),
        pose_xy=f32(r.uniform(0, 1, (B, 2))),
    )


def perturb_padding(batch, seed=1):
    """New values in every padded object slot, padded token and the padded sample."""
    r = np.random.default_rng(seed)
    out = dict(batch)
    om = np.asarray(batch["object_mask"]) & np.asarray(batch["valid"])[:, None]
    hm = np.asarray(batch["hint_mask"]) & np.asarray(batch["valid"])[:, None, None]
    for k in ("xyz", "rgb", "object_center", "object_color", "object_num_points"):
        a = np.asarray(batch[k]).copy()
        noise = r.uniform(2.0, 9.0, a.shape).astype(a.dtype)
        sel = om.reshape(om.shape + (1,) * (a.ndim - 2))
        out[k] = jnp.asarray(np.where(sel, a, noise))
    ids = np.asarray(batch["hint_ids"])
    out["hint_ids"] = jnp.asarray(np.where(hm, ids, r.integers(0, V, ids.shape)), jnp.int32)
    return out


_MODELS = {}


def get_model(family, stage, quirks=False):
    key = (family, stage, quirks)
    if key not in _MODELS:
        pointnet = family == "text2loc" and stage == "coarse" and not quirks
        _MODELS[key] = build_model(make_cfg(family, quirks, pointnet), stage, rngs=nnx.Rngs(0))
    return _MODELS[key]


def jitted(model):
    """(eval_fn(state, batch), train_fn(state, batch, rng) -> (out, new_state)) via split/merge."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def eval_fn(state, batch):
        return nnx.merge(graphdef, state)(batch)

    @jax.jit
    def train_fn(state, batch, rng):
        m = nnx.merge(graphdef, state)
        out = m(batch, train=True, rng=rng)
        return out, nnx.state(m)

    return state, eval_fn, train_fn


def _valid(x):
    return jax.tree.map(lambda a: np.asarray(a)[:3], x)


@pytest.mark.parametrize("stage", ["coarse", "fine"])
@pytest.mark.parametrize("family", FAMILIES)
def test_forward_masks_jit_train(family, stage):
    model = get_model(family, stage)
    state, eval_fn, train_fn = jitted(model)
    batch = make_batch()
    out = eval_fn(state, batch)
    if stage == "coarse":
        text, cells = out
        d = model.cfg.coarse_embed_dim
        assert text.shape == (B, d) and cells.shape == (B, d)
        np.testing.assert_allclose(np.linalg.norm(text, axis=-1), 1.0, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(cells, axis=-1)[:3], 1.0, atol=1e-5)
    else:
        assert out.shape == (B, 2)
    assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree.leaves(out))
    # Mask invariance (eval): padded objects / tokens / samples do not change real outputs.
    other = perturb_padding(batch)
    for a, b in zip(jax.tree.leaves(_valid(out)), jax.tree.leaves(_valid(eval_fn(state, other)))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)

    # Train mode: BatchNorm statistics move, same rng -> same result, padding still invisible
    # (dropout keys are the same for both batches, so only padding values differ).
    rng = jax.random.key(7)
    out1, new1 = train_fn(state, batch, rng)
    out2, new2 = train_fn(state, batch, rng)
    out3, new3 = train_fn(state, other, rng)
    for a, b in zip(jax.tree.leaves(out1), jax.tree.leaves(out2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(_valid(out1)), jax.tree.leaves(_valid(out3))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    old_stats = nnx.state(model, nnx.BatchStat)
    s1 = new1.filter(nnx.BatchStat)
    s3 = new3.filter(nnx.BatchStat)
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(old_stats), jax.tree.leaves(s1)))
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s3)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    # dropout is live in train mode: another key gives another output
    out4, _ = train_fn(state, batch, jax.random.key(8))
    assert not np.allclose(np.asarray(jax.tree.leaves(out1)[0]), np.asarray(jax.tree.leaves(out4)[0]))


def test_train_requires_rng_when_dropout():
    model = get_model("mambaplace", "fine")
    graphdef, state = nnx.split(model)
    with pytest.raises(ValueError, match="rng"):  # raised while tracing; nothing is compiled
        jax.eval_shape(lambda s: nnx.merge(graphdef, s)(make_batch(), train=True), state)


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_dropout_mask_is_bernoulli_and_keyed(rate):
    """nn.attention.Dropout's hashed mask: the drop rate, independence of neighbouring elements
    and of two keys (within 6 standard deviations at 2**18 elements), the scaling, the gradient,
    one mask per key; the identity in eval mode and at rate 0."""
    from mambaplace_jax.nn.attention import Dropout

    x = jnp.asarray(np.random.default_rng(0).uniform(1.0, 2.0, (256, 1024)), jnp.float32)
    drop = Dropout(rate)
    y = np.asarray(drop(x, deterministic=False, rngs=jax.random.key(1)))
    kept = y != 0
    n = kept.size
    tol = lambda p: 6 * np.sqrt(p * (1 - p) / n)  # noqa: E731
    assert abs((~kept).mean() - rate) < tol(rate)
    np.testing.assert_allclose(y[kept], np.asarray(x)[kept] / (1 - rate), rtol=1e-6)
    both = (~kept[:, 1:] & ~kept[:, :-1]).mean()  # neighbours dropped together: rate**2
    assert abs(both - rate**2) < tol(rate**2)
    other = np.asarray(drop(x, deterministic=False, rngs=jax.random.key(2))) != 0
    agree = (other == kept).mean()  # independent masks agree with probability p^2 + (1-p)^2
    assert abs(agree - (rate**2 + (1 - rate) ** 2)) < tol(0.5)
    np.testing.assert_array_equal(y, drop(x, deterministic=False, rngs=jax.random.key(1)))
    g = jax.grad(lambda v: jnp.sum(drop(v, deterministic=False, rngs=jax.random.key(1))))(x)
    np.testing.assert_allclose(np.asarray(g), kept / (1 - rate), rtol=1e-6)
    assert drop(x, deterministic=True) is x
    assert Dropout(0.0)(x, deterministic=False) is x
    with pytest.raises(ValueError, match="key"):
        drop(x, deterministic=False)


@pytest.mark.parametrize("family", FAMILIES)
def test_reference_quirks_forward(family):
    """Quirks: zero-padded 28 slots and unmasked pooling; padded tokens now matter."""
    model = get_model(family, "coarse", quirks=True)
    graphdef, state = nnx.split(model)
    text_fn = jax.jit(lambda s, b: nnx.merge(graphdef, s).encode_text(b))
    cell_fn = jax.jit(lambda s, b: nnx.merge(graphdef, s).encode_cells(b))
    batch = make_batch()
    cells = cell_fn(state, batch)
    assert cells.shape == (B, model.cfg.coarse_embed_dim)
    np.testing.assert_allclose(np.linalg.norm(cells, axis=-1)[:3], 1.0, atol=1e-5)
    # cells: padded object slots are zeroed, so their values still do not matter ...
    np.testing.assert_allclose(_valid(cells), _valid(cell_fn(state, perturb_padding(batch))), atol=1e-6)
    # ... but the number of zero slots does (the reference pools over 28 slots, zeros included)
    fewer = dict(batch, object_mask=batch["object_mask"].at[2, 5].set(False))
    assert not np.allclose(cell_fn(state, fewer)[2], cells[2])
    # text: pad tokens take part in attention and the max
    text = text_fn(state, batch)
    assert not np.allclose(_valid(text), _valid(text_fn(state, perturb_padding(batch))))


def test_release_fine_quirk_scans_across_batch():
    """With quirks the release's hint Mamba runs over the batch axis: sample b sees samples < b."""
    model = get_model("mambaplace_release", "fine", quirks=True)
    graphdef, state = nnx.split(model)
    fn = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b))
    batch = make_batch()
    batch["valid"] = jnp.ones((B,), bool)
    base = np.asarray(fn(state, batch))
    ids = batch["hint_ids"].at[1].set((batch["hint_ids"][1] + 1) % V)
    changed = np.asarray(fn(state, dict(batch, hint_ids=ids)))
    np.testing.assert_allclose(changed[0], base[0], atol=1e-6)  # causal: earlier sample untouched
    assert not np.allclose(changed[2:], base[2:])  # later samples depend on sample 1


def test_t5_backbone_features_and_width_check(tmp_path):
    c = base_config("mambaplace", "tiny")
    c.model.text.backbone = "t5"
    c.model.object_features = ("color", "position", "num")
    cfg = ModelConfig.from_config(c.model)
    model = build_model(cfg, "coarse", rngs=nnx.Rngs(0))
    assert model.language_encoder.embedding is None
    graphdef, state = nnx.split(model)
    encode = jax.jit(lambda s, b: nnx.merge(graphdef, s).encode_text(b))
    batch = make_batch()
    r = np.random.default_rng(3)
    batch["hint_t5"] = jnp.asarray(r.normal(size=(B, 6, 7, cfg.text.word_dim)), jnp.float32)
    batch["hint_t5_mask"] = jnp.asarray(np.arange(7)[None, None] < r.integers(1, 8, (B, 6, 1)))
    text = encode(state, batch)
    assert text.shape == (B, cfg.coarse_embed_dim)
    np.testing.assert_allclose(np.linalg.norm(text, axis=-1), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="word_dim"):
        encode(state, dict(batch, hint_t5=batch["hint_t5"][..., :-1]))
    (tmp_path / "config.json").write_text(json.dumps({"d_model": 48}))
    c.model.text.t5_dir = str(tmp_path)
    with pytest.raises(ValueError, match="d_model=48"):
        ModelConfig.from_config(c.model)


def test_config_errors():
    with pytest.raises(ValueError, match="vocab_size"):
        ModelConfig.from_config(base_config("text2loc", "tiny").model)
    c = base_config("text2loc", "tiny")
    c.model.object_features = ("class", "shape")
    with pytest.raises(ValueError, match="object_features"):
        ModelConfig.from_config(c.model, vocab_size=V)
    for fam in FAMILIES:
        for size in ("tiny", "small", "paper"):
            cfg = ModelConfig.from_config(base_config(fam, size).model, vocab_size=V)
            assert cfg.family == fam and cfg.scan_mode is None


def test_pointnet_stage_transfers_by_path():
    cfg = make_cfg("text2loc")
    pn = build_model(cfg, "pointnet", rngs=nnx.Rngs(5))
    graphdef, state = nnx.split(pn)
    out = jax.eval_shape(lambda s, x: nnx.merge(graphdef, s)(x, x), state, jnp.ones((3, P, 3)))
    assert out["class_logits"].shape == (3, 22) and out["color_logits"].shape == (3, 8)
    coarse = get_model("text2loc", "coarse")
    nnx.update(coarse.object_encoder.pointnet, nnx.state(pn))
    for a, b in zip(jax.tree.leaves(nnx.state(pn)), jax.tree.leaves(nnx.state(coarse.object_encoder.pointnet))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _torch_keys(model, family, stage):
    """Torch keys of our model, mapped back through the inverse of the rename table."""
    keys = set(torch_param_table(model))
    for pat, rep in TORCH_RENAMES[family][stage]:
        src = pat.lstrip("^").replace("\\.", ".")
        keys = {(src + k[len(rep):]) if k.startswith(rep) else k for k in keys}
    return keys


def test_torch_names_follow_the_originals():
    t2l = _torch_keys(get_model("text2loc", "coarse"), "text2loc", "coarse")
    for k in ("obj_inter_module.1.self_attn.in_proj_weight", "obj_inter_module.0.norm2.bias",
              "language_encoder.intra_module.0.linear1.weight", "language_encoder.inter_mlp.0.1.running_var",
              "language_encoder.inter_module.0.self_attn.out_proj.weight",
              "object_encoder.mlp_merge.0.0.weight", "object_encoder.num_encoder.1.1.num_batches_tracked",
              "object_encoder.pointnet.sa1.point_conv.local_nn.0.0.weight", "object_encoder.pointnet.lin2.bias"):
        assert k in t2l, k
    rel = _torch_keys(get_model("mambaplace_release", "coarse"), "mambaplace_release", "coarse")
    for k in ("layers.mixer.A_log", "layers.mixer.conv1d.weight", "layers.norm.weight",
              "language_encoder.mamba_layer_inter.dt_bias", "language_encoder.mamba_layer_inter.norm.weight"):
        assert k in rel, k
    fine = set(torch_param_table(get_model("mambaplace_release", "fine")))
    for k in ("mlp_offsets.0.weight", "mlp_offsets.2.bias", "cross_hints.1.multihead_attn.in_proj_bias",
              "cross_objects.0.norm3.weight", "layers.mixer.x_proj.weight"):
        assert k in fine, k
    kw = conversion_kwargs(make_cfg("text2loc"), "fine")  # embedding backbone, no "class"
    assert kw["allow_missing"] == (r"language_encoder\.embedding\.weight",)
    assert r"object_encoder\.pointnet\..*" in kw["ignore"]
    assert get_model("text2loc", "fine").object_encoder.pointnet is None


def test_class_embed_reads_the_label_and_maps_like_the_reference():
    from mambaplace_jax.data.scene import CLASSES, KNOWN_CLASSES
    from mambaplace_jax.models.object_encoder import CLASS_EMBED_INDEX, ObjectEncoder

    cfg = make_cfg("text2loc", pointnet=True, class_embed=True)
    enc = ObjectEncoder(cfg, 16, rngs=nnx.Rngs(0))
    assert enc.pointnet is None and enc.class_embedding is not None
    assert [KNOWN_CLASSES[i - 1] for i in np.asarray(CLASS_EMBED_INDEX)] == list(CLASSES)
    rng = np.random.default_rng(0)
    batch = {"xyz": np.zeros((2, 3, 4, 3), np.float32), "rgb": np.zeros((2, 3, 4, 3), np.float32),
             "object_color": rng.random((2, 3, 3), np.float32),
             "object_center": rng.random((2, 3, 3), np.float32),
             "object_num_points": rng.random((2, 3), np.float32) * 100,
             "object_label": np.array([[0, 1, 2], [0, 5, 21]], np.int32)}
    mask = np.ones((2, 3), bool)
    a = enc(batch, object_mask=mask)
    b = enc({**batch, "object_label": np.array([[0, 1, 2], [0, 6, 21]], np.int32)}, object_mask=mask)
    assert np.abs(np.asarray(a - b))[1, 1].max() > 0  # the label changes the object's vector
    np.testing.assert_array_equal(np.asarray(a)[0], np.asarray(b)[0])


def _switched(stage, section, key, value):
    c = base_config("mambaplace", "tiny")
    c.model.object_features = ("color", "position", "num")
    c.model[section][key] = value
    return build_model(ModelConfig.from_config(c.model, vocab_size=V), stage, rngs=nnx.Rngs(0))


@pytest.mark.parametrize("stage,section,key,value,attr", [
    ("coarse", "text", "tam_head", "per_hint", "language_encoder.out_mlp"),
    ("coarse", "text", "tam_head", "after_pool", "language_encoder.out_mlp"),
    ("coarse", "text", "tam_mamba", False, "language_encoder.tam_block"),
    ("coarse", "text", "tam_residual_attention", True, None),
    ("coarse", "cell", "pcm_residual", False, None),
    ("coarse", "cell", "pcm_blocks", 1, "cell_encoder.pcm_blocks"),
    ("fine", "fine", "fusion", "ccat", "cross_hints"),
    ("fine", "fine", "fusion", "ccam_release", "layers"),
])
def test_mambaplace_departures_are_switches(stage, section, key, value, attr):
    """Each place where the paper variant departs from the released code is a config switch that
    changes the model (structure where `attr` names the part, else the output) and stays masked."""
    base, model = get_model("mambaplace", stage), _switched(stage, section, key, value)
    if attr is not None:
        def part(m):
            for name in attr.split("."):
                m = getattr(m, name)
            return m
        before, after = part(base), part(model)
        assert (before is None) != (after is None) or len(before) != len(after)
    _, eval_base, _ = jitted(base)
    state, eval_fn, _ = jitted(model)
    batch = make_batch()
    out = eval_fn(state, batch)
    assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree.leaves(out))
    padded = eval_fn(state, perturb_padding(batch))
    for a, b in zip(jax.tree.leaves(_valid(out)), jax.tree.leaves(_valid(padded))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    if attr is None:
        base_out = eval_base(nnx.split(base)[1], batch)
        assert any(not np.allclose(np.asarray(a), np.asarray(b))
                   for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(base_out)))


def test_tam_head_default_and_the_pre_switch_configs():
    c = base_config("mambaplace", "small")
    assert ModelConfig.from_config(c.model, vocab_size=V).text.tam_head == "none"
    old = c.model.to_dict()
    del old["text"]["tam_head"]  # a config.json written before the switch existed
    assert ModelConfig.from_config(old, vocab_size=V).text.tam_head == "after_pool"
    c.model.text.tam_head = "after_max"
    with pytest.raises(ValueError, match="tam_head"):
        ModelConfig.from_config(c.model, vocab_size=V)
    c.model.text.tam_head, c.model.fine.fusion = "none", "ccam2"
    with pytest.raises(ValueError, match="fine.fusion"):
        ModelConfig.from_config(c.model, vocab_size=V)


def test_fps_start_default_and_the_configs_with_the_old_bool():
    c = base_config("text2loc", "small")
    assert ModelConfig.from_config(c.model, vocab_size=V).pointnet.fps_start == "random"
    for old_bool, start in ((True, "random"), (False, "first")):
        old = c.model.to_dict()
        del old["pointnet"]
        old["fps_random_start"] = old_bool  # a config.json written before model.pointnet
        assert ModelConfig.from_config(old, vocab_size=V).pointnet.fps_start == start
    c.model.pointnet.fps_start = "last"
    with pytest.raises(ValueError, match="pointnet.fps_start"):
        ModelConfig.from_config(c.model, vocab_size=V)


def test_training_fps_start_draws_only_for_random_with_a_key():
    """The one place the coarse / fine object encoder and the PointNet stage's loss decide."""
    from mambaplace_jax.nn.pointnet import training_fps_start

    key = jax.random.key(0)
    assert training_fps_start("first", key, (B, 4), P) is None
    assert training_fps_start("random", None, (B, 4), P) is None
    starts = np.asarray(training_fps_start("random", key, (B, 4), P))
    assert starts.shape == (3, B, 4) and len(np.unique(starts[0])) > 1


@pytest.mark.parametrize("random_start", [True, False])
def test_pointnet_fps_start_random_in_training_first_otherwise(random_start):
    """``model.pointnet.fps_start`` (random | first): with a key (a train step folds the step
    into it) each call draws new starts, per object and per SA stage, as the originals'
    ``fps(random_start=True)``; without one (evaluation), or with "first", FPS starts at point
    0, reproducibly."""
    from mambaplace_jax.nn.pointnet import random_fps_start

    cfg = dataclasses.replace(make_cfg("text2loc", pointnet=True), pointnet=PointNetConfig(
        fps_start="random" if random_start else "first"))
    model = build_model(cfg, "coarse", rngs=nnx.Rngs(0))
    batch = make_batch(m=4)
    graphdef, state = nnx.split(model.object_encoder)
    run = jax.jit(lambda s, rng: nnx.merge(graphdef, s)(batch, object_mask=batch["object_mask"],
                                                        train=False, rng=rng))
    key = jax.random.key(3)
    step0, step1 = (run(state, jax.random.fold_in(key, s)) for s in (0, 1))
    first = run(state, None)
    np.testing.assert_array_equal(first, run(state, None))
    real = np.asarray(batch["object_mask"])
    if random_start:
        assert not np.allclose(np.asarray(step0)[real], np.asarray(step1)[real])
        assert not np.allclose(np.asarray(step0)[real], np.asarray(first)[real])
        starts = np.asarray(random_fps_start(key, (B, 4), P))  # (3 stages, B, objects)
        assert all(len(np.unique(s)) > 1 for s in starts.reshape(3, -1))
    else:
        np.testing.assert_array_equal(step0, first)
