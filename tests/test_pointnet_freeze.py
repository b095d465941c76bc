"""``train.pointnet_freeze``: a frozen PointNet++ whose per-object features are cached on disk."""

import json
import logging
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import nnx

from mambaplace_jax import config as cfg
from mambaplace_jax import workdir
from mambaplace_jax.data import batching, store
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.errors import ConfigError
from mambaplace_jax.models import merge, pointnet_cache, split_model
from mambaplace_jax.models.object_encoder import frozen_pointnet_features, slots_transform
from mambaplace_jax.models.pointnet_cache import ObjectPointNetFeatures, PointNetFeatureCache
from mambaplace_jax.train import loop

REPO = Path(__file__).resolve().parents[1]
SEED = 3


def _tiny(**overrides):
    c = cfg.load_config_file(str(REPO / "configs/tiny.py"))
    return cfg.apply_overrides(c, [f"{k}={v}" for k, v in overrides.items()])


@pytest.fixture(scope="module")
def frozen(tiny_city):
    """A frozen tiny coarse model with a PointNet++, the training split and its point count."""
    config = _tiny(**{"model.class_embed": False, "train.pointnet_freeze": True})
    model = workdir.build_stage_model(config, "coarse", 50)
    assert model.object_encoder.cfg.pointnet_frozen
    return config, model, SplitData(store.load_dataset(tiny_city), "train")


def _cache(cache_dir, model, data, city, **kw):
    kw = {"num_points": 32, "seed": SEED, **kw}
    return PointNetFeatureCache(cache_dir, model.object_encoder.pointnet, data, city, **kw)


@pytest.fixture(scope="module")
def computed(frozen, tiny_city, tmp_path_factory):
    """A cache computed once (641 objects in 3 calls of 256, the last padded)."""
    _, model, data = frozen
    cache = _cache(tmp_path_factory.mktemp("pn-cache"), model, data, tiny_city)
    return cache, cache.features()


def test_config_flag_parses_and_is_validated():
    c = _tiny(**{"train.pointnet_freeze": "true"})
    assert c.train.pointnet_freeze is True and cfg.validate(c) is c
    assert cfg.base_config("mambaplace", "paper").train.pointnet_freeze is False
    with pytest.raises(ConfigError, match="train.pointnet_freeze expects true/false"):
        _tiny(**{"train.pointnet_freeze": "maybe"})
    d = c.to_dict()
    d["train"]["pointnet_freeze"] = "yes"  # e.g. a hand-edited config.json
    with pytest.raises(ConfigError, match="train.pointnet_freeze='yes': must be true or false"):
        cfg.validate(ml_collections.ConfigDict(d))


def test_cache_is_computed_once_then_read(computed, frozen, tiny_city):
    cache, feats = computed
    _, model, data = frozen
    n = len(data.obj_label)
    assert cache.hit is False and cache.num_computed == n and cache.num_calls == 3
    assert feats.shape == (n, 256) and feats.dtype == np.float32 and np.abs(feats).max() > 0
    again = _cache(cache.directory, model, data, tiny_city)
    assert again.path == cache.path
    np.testing.assert_array_equal(again.features(), feats)
    assert again.hit is True and again.num_computed == 0 and again.num_calls == 0


def test_cached_features_are_the_frozen_pointnet_of_the_fixed_draw(computed, frozen):
    """One draw over all objects from ``default_rng(seed)`` (the cache draws it 256 objects at a
    time), each object through the eval-mode PointNet++ on its own."""
    cache, feats = computed
    _, model, data = frozen
    pn = model.object_encoder.pointnet
    n = len(data.obj_label)
    xyz, rgb = batching.sample_points(data, np.arange(n), 32, np.random.default_rng(SEED))
    graphdef, state = nnx.split(pn)
    run = jax.jit(lambda s, x, c: nnx.merge(graphdef, s)(x, c, train=False)["features2"])
    want = run(state, jnp.asarray(xyz[:, None]), jnp.asarray(rgb[:, None]))[:, 0]
    np.testing.assert_allclose(feats, np.asarray(want), atol=1e-5, rtol=0)
    for o in (0, 1, n - 1):  # a one-object call: the object alone decides its features
        one = run(state, jnp.asarray(xyz[o:o + 1]), jnp.asarray(rgb[o:o + 1]))[0]
        np.testing.assert_allclose(feats[o], np.asarray(one), atol=1e-5, rtol=0)


def test_key_follows_the_weights_statistics_dataset_and_draw(frozen, tiny_city, tmp_path):
    config, model, data = frozen
    base = _cache(tmp_path, model, data, tiny_city)
    copy = tmp_path / "copy"  # the same manifest elsewhere: the same key
    copy.mkdir()
    shutil.copy(tiny_city / store.MANIFEST, copy / store.MANIFEST)
    assert _cache(tmp_path, model, data, copy).path == base.path
    manifest = json.loads((copy / store.MANIFEST).read_text())
    manifest["source"] = {"edited": True}
    (copy / store.MANIFEST).write_text(json.dumps(manifest))
    assert _cache(tmp_path, model, data, copy).path != base.path
    for kw in ({"seed": SEED + 1}, {"num_points": 16}, {"color": False}):
        assert _cache(tmp_path, model, data, tiny_city, **kw).path != base.path
    # A changed weight, or a changed BatchNorm statistic, is another PointNet++.
    for pick in (lambda pn: pn.lin2.kernel, lambda pn: pn.sa1.point_conv.local_nn.layers[0].bn.running_var):
        other = workdir.build_stage_model(config, "coarse", 50)
        var = pick(other.object_encoder.pointnet)
        var.set_value(var.get_value().at[0].add(1e-3))
        assert _cache(tmp_path, other, data, tiny_city).path != base.path
    assert base.identity["split"] == "train" and base.identity["format_version"] == 1


@pytest.mark.parametrize("damage", ["truncate", "tamper"])
def test_corrupt_cache_file_is_moved_aside_and_recomputed(computed, frozen, tiny_city, tmp_path,
                                                          damage, caplog):
    cache, feats = computed
    _, model, data = frozen
    path = tmp_path / cache.path.name
    if damage == "truncate":
        path.write_bytes(cache.path.read_bytes()[:5000])
    else:  # a whole file whose features were edited after the checksum was taken
        with np.load(cache.path, allow_pickle=False) as z:
            arrays = dict(z)
        arrays["features"][3, 7] += 1.0
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    fresh = _cache(tmp_path, model, data, tiny_city)
    assert fresh.path == path
    with caplog.at_level(logging.WARNING, logger=pointnet_cache.__name__):
        got = fresh.features()
    assert fresh.hit is False and fresh.num_computed == len(feats)
    assert "corrupt" in caplog.text and path.with_name(path.name + ".corrupt").exists()
    np.testing.assert_allclose(got, feats, atol=1e-6, rtol=0)
    again = _cache(tmp_path, model, data, tiny_city)
    again.features()
    assert again.hit is True


def test_object_encoder_reads_cached_features_as_the_frozen_pointnet_computes(
        computed, frozen, tmp_path):
    """A batch whose points are the cache's draw: the encoder with ``object_pointnet`` equals
    the encoder running the frozen PointNet++ (compacted slots, train mode, random FPS allowed),
    and the frozen PointNet++ gets no gradient and keeps its statistics."""
    _, feats = computed
    config, model, data = frozen
    assert slots_transform(model.object_encoder.cfg, "coarse", pointnet_cached=True) is None
    add_slots = slots_transform(model.object_encoder.cfg, "coarse")
    tok = loop.load_tokenizer(tmp_path, data)
    batch = next(loop.make_iterator("coarse", data, config, tok, train=False, batch_size=4, seed=0))
    idx = batch["object_index"]
    real = idx >= 0
    xyz, rgb = batching.sample_points(data, np.arange(len(feats)), 32, np.random.default_rng(SEED))
    for key, points in (("xyz", xyz), ("rgb", rgb)):
        batch[key] = np.where(real[..., None, None], points[np.maximum(idx, 0)], 0)
    cached = ObjectPointNetFeatures(feats)(batch)
    assert cached["object_pointnet"].shape == idx.shape + (256,)
    assert not cached["object_pointnet"][~real].any()
    assert "xyz" not in cached and "rgb" not in cached  # the points stay on the host
    graphdef, params, rest = split_model(model.object_encoder)

    def encode(params, rest, batch, train):
        """Output, gradient of its square sum and the variables after the call."""
        def loss(params):
            enc = merge(graphdef, params, rest)
            y = enc(batch, object_mask=batch["object_mask"], train=train, rng=jax.random.PRNGKey(1))
            return jnp.sum(y * y), (y, nnx.state(enc, nnx.Not(nnx.Param)))
        grads, (y, after) = jax.grad(loss, has_aux=True)(params)
        return y, grads, after

    slotted = add_slots(batch)
    pn_graph, pn_state = nnx.split(model.object_encoder.pointnet)
    fly = jax.jit(lambda s, b: frozen_pointnet_features(
        nnx.merge(pn_graph, s), b["xyz"], b["rgb"], object_mask=b["object_mask"],
        slots=b["object_slots"]))(pn_state, slotted)
    np.testing.assert_allclose(cached["object_pointnet"], np.asarray(fly), atol=1e-5, rtol=0)
    encode = jax.jit(encode, static_argnums=3)
    # Train mode normalizes by the batch statistics of 4 cells, which amplifies the ~1e-8
    # rounding differences of the two PointNet++ runs (other row blocks) about 1000-fold.
    for train, atol in ((False, 1e-5), (True, 1e-4)):
        y_cached, g_cached, _ = encode(params, rest, cached, train)
        y_fly, g_fly, rest_fly = encode(params, rest, slotted, train)
        np.testing.assert_allclose(np.asarray(y_cached), np.asarray(y_fly), atol=atol, rtol=0)
        for g in (g_cached, g_fly):
            assert not any(np.asarray(x).any() for x in jax.tree.leaves(g["pointnet"]))
            assert any(np.asarray(x).any() for x in jax.tree.leaves(g["mlp_pointnet"]))
        for before, after in zip(jax.tree.leaves(rest["pointnet"]),
                                 jax.tree.leaves(rest_fly["pointnet"]), strict=True):
            np.testing.assert_array_equal(np.asarray(before), np.asarray(after))
    unfrozen = workdir.build_stage_model(_tiny(**{"model.class_embed": False}), "coarse", 50)
    with pytest.raises(ValueError, match="pointnet_freeze"):
        unfrozen.object_encoder(cached, object_mask=jnp.asarray(batch["object_mask"]))


def test_frozen_coarse_run_leaves_pointnet_bit_identical(tiny_city, tmp_path, monkeypatch):
    """Two steps with a weight decay: every PointNet++ parameter and BatchNorm statistic is as
    initialised, the rest trains, the batches carry the cached features (no PointNet++ slots),
    and the run logs the frozen random PointNet++ and the cache."""
    import orbax.checkpoint as ocp
    from mambaplace_jax.checkpointing import Checkpointer

    made = []
    real = loop.slots_transform
    monkeypatch.setattr(loop, "slots_transform", lambda *a, **kw: made.append(real(*a, **kw)))

    config = _tiny(**{"model.class_embed": False, "train.pointnet_freeze": True,
                      "train.max_steps": 2, "data.prefetch": 0, "train.coarse.weight_decay": 0.01})
    config.data.dir, config.data.cache_dir = str(tiny_city), str(tmp_path / "cache")
    lines = []
    loop.train_and_evaluate(config, str(tmp_path / "w"), "coarse", log=lines.append)
    text = "\n".join(lines)
    assert made == [None]
    assert "random initialisation" in text
    assert "frozen PointNet++ features of the train split: computed for 641 objects" in text
    assert list((tmp_path / "cache" / "pointnet-features").glob("pointnet-*.npz"))
    ck = Checkpointer(str(tmp_path / "w" / "checkpoints" / "coarse"))
    saved = ocp.StandardCheckpointer().restore(
        tmp_path / "w" / "checkpoints" / "coarse" / str(ck.latest_step()) / "model")
    tok = loop.load_tokenizer(tmp_path / "w", SplitData(store.load_dataset(tiny_city), "train"))
    _, params0, rest0 = split_model(workdir.build_stage_model(config, "coarse", tok.vocab_size))
    pn = lambda tree: jax.tree.leaves(tree["object_encoder"]["pointnet"])
    for a, b in zip(pn(params0) + pn(rest0), pn(saved["params"]) + pn(saved["rest"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    others = [(k, a, b) for k in params0 for a, b in zip(
        jax.tree.leaves(params0[k]), jax.tree.leaves(saved["params"][k]), strict=True)
        if k != "object_encoder"]
    changed = [not np.array_equal(np.asarray(a), np.asarray(b)) for _, a, b in others]
    assert sum(changed) > len(changed) // 2
    mlp0, mlp1 = (jax.tree.leaves(t["object_encoder"]["mlp_pointnet"]) for t in (params0, saved["params"]))
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(mlp0, mlp1))
