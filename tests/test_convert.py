"""The strict PyTorch -> NNX converter, with numpy state dicts (no torch needed, except one test)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp
from flax import nnx

from mambaplace_jax.convert import (
    ConversionError,
    Transform,
    load_torch_state,
    state_dict_from_file,
    torch_param_table,
    torch_state_dict,
)
from mambaplace_jax.nn.attention import MultiheadAttention
from mambaplace_jax.nn.mlp import MLP


class DepthwiseConv(nnx.Module):
    """Stores a depthwise conv as (K, C) and declares torch's (C, 1, K) layout via the hook."""

    def __init__(self, c, k, *, rngs):
        self.weight = nnx.Param(jax.random.normal(rngs.params(), (k, c)))
        self.bias = nnx.Param(jnp.zeros((c,)))

    def torch_params(self):
        dw = Transform("dwconv", lambda w: w[:, 0, :].T, lambda k: k.T[:, None, :])
        return {"weight": (("weight",), dw), "bias": ("bias", None)}


class Toy(nnx.Module):
    """A bit of every naming rule: built-ins, hooks, lists, plain Params, a sub-module alias."""

    def __init__(self, rngs):
        self.embed = nnx.Embed(5, 4, rngs=rngs)
        self.conv = nnx.Conv(4, 6, kernel_size=(3,), rngs=rngs)
        self.norm = nnx.RMSNorm(6, rngs=rngs)
        self.ln = nnx.LayerNorm(6, rngs=rngs)
        self.attn = MultiheadAttention(6, 2, rngs=rngs)
        self.mlp = MLP([6, 3, 2], final_relu=False, rngs=rngs)
        self.blocks = nnx.List([nnx.Linear(2, 2, rngs=rngs), nnx.Linear(2, 3, use_bias=False, rngs=rngs)])
        self.dw = DepthwiseConv(6, 4, rngs=rngs)
        self.A_log = nnx.Param(jax.random.normal(rngs.params(), (6, 3)))
        self.inner = Inner(rngs)

    def torch_params(self):
        # Model-level alias: torch calls our `inner` sub-module "legacy_name".
        return {"legacy_name": (("inner",), None)}


class Inner(nnx.Module):
    def __init__(self, rngs):
        self.proj = nnx.Linear(3, 4, rngs=rngs)


TOY_KEYS = {
    "embed.weight": (5, 4),
    "conv.weight": (6, 4, 3),
    "conv.bias": (6,),
    "norm.weight": (6,),
    "ln.weight": (6,),
    "ln.bias": (6,),
    "attn.in_proj_weight": (18, 6),
    "attn.in_proj_bias": (18,),
    "attn.out_proj.weight": (6, 6),
    "attn.out_proj.bias": (6,),
    "mlp.0.0.weight": (3, 6),
    "mlp.0.0.bias": (3,),
    "mlp.0.1.weight": (3,),
    "mlp.0.1.bias": (3,),
    "mlp.0.1.running_mean": (3,),
    "mlp.0.1.running_var": (3,),
    "mlp.1.0.weight": (2, 3),
    "mlp.1.0.bias": (2,),
    "mlp.1.1.weight": (2,),
    "mlp.1.1.bias": (2,),
    "mlp.1.1.running_mean": (2,),
    "mlp.1.1.running_var": (2,),
    "blocks.0.weight": (2, 2),
    "blocks.0.bias": (2,),
    "blocks.1.weight": (3, 2),
    "dw.weight": (6, 1, 4),
    "dw.bias": (6,),
    "A_log": (6, 3),
    "legacy_name.proj.weight": (4, 3),
    "legacy_name.proj.bias": (4,),
}


def random_torch_state(seed=0, dtype=np.float32):
    r = np.random.default_rng(seed)
    out = {k: r.standard_normal(shape).astype(dtype) for k, shape in TOY_KEYS.items()}
    out["mlp.0.1.num_batches_tracked"] = np.array(7, np.int64)
    out["mlp.1.1.num_batches_tracked"] = np.array(7, np.int64)
    return out


def leaves(module):
    return {p: np.asarray(v.get_value()) for p, v in nnx.to_flat_state(nnx.state(module))}


def test_table_names_and_export_shapes():
    model = Toy(nnx.Rngs(0))
    table = torch_param_table(model)
    assert {k for k, r in table.items() if r.path is not None} == set(TOY_KEYS)
    assert table["mlp.0.1.num_batches_tracked"].path is None  # known, deliberately not loaded
    assert table["attn.in_proj_weight"].path == ("attn", "in_proj", "kernel")
    assert table["legacy_name.proj.weight"].path == ("inner", "proj", "kernel")
    exported = torch_state_dict(model)
    assert {k: v.shape for k, v in exported.items()} == TOY_KEYS
    assert torch_param_table(model, prefix="enc")["enc.mlp.1.0.weight"].path == (
        "mlp", "layers", 1, "linear", "kernel"
    )


def test_round_trip_and_transforms():
    src = random_torch_state()
    model = load_torch_state(Toy(nnx.Rngs(1)), src)
    np.testing.assert_array_equal(model.attn.in_proj.kernel.get_value(), src["attn.in_proj_weight"].T)
    np.testing.assert_array_equal(model.conv.kernel.get_value(), src["conv.weight"].transpose(2, 1, 0))
    np.testing.assert_array_equal(model.dw.weight.get_value(), src["dw.weight"][:, 0, :].T)
    np.testing.assert_array_equal(model.mlp.layers[1].bn.running_var.get_value(), src["mlp.1.1.running_var"])
    back = torch_state_dict(model)
    for k in TOY_KEYS:
        np.testing.assert_array_equal(back[k], src[k], err_msg=k)
    # NNX -> torch -> NNX into a differently initialised module is exact.
    other = load_torch_state(Toy(nnx.Rngs(2)), back)
    a, b = leaves(model), leaves(other)
    assert a.keys() == b.keys()
    for p in a:
        np.testing.assert_array_equal(a[p], b[p], err_msg=str(p))


def test_loaded_module_runs_and_changes_output():
    src = random_torch_state(3)
    m = Toy(nnx.Rngs(0))
    x = jnp.ones((2, 4, 6))
    before = m.attn(x, x, x)
    load_torch_state(m, src)
    after = m.attn(x, x, x)
    assert not np.allclose(before, after)


def test_unused_key_raises_with_name():
    src = random_torch_state()
    src["extra.weight"] = np.zeros(3, np.float32)
    src["another.thing"] = np.zeros(1, np.float32)
    with pytest.raises(ConversionError) as e:
        load_torch_state(Toy(nnx.Rngs(0)), src)
    assert sorted(e.value.unused) == ["another.thing", "extra.weight"]
    assert "extra.weight" in str(e.value) and "another.thing" in str(e.value)
    assert not e.value.missing and not e.value.mismatched


def test_missing_target_raises_with_name():
    src = random_torch_state()
    del src["attn.in_proj_bias"], src["mlp.1.1.running_mean"]
    with pytest.raises(ConversionError) as e:
        load_torch_state(Toy(nnx.Rngs(0)), src)
    assert sorted(e.value.missing) == ["attn.in_proj_bias", "mlp.1.1.running_mean"]
    assert "attn.in_proj_bias" in str(e.value) and "mlp/layers/1/bn/running_mean" in str(e.value)


def test_shape_mismatch_raises_with_both_shapes_and_writes_nothing():
    src = random_torch_state()
    src["blocks.1.weight"] = np.zeros((3, 5), np.float32)  # torch (3, 2) = NNX kernel (2, 3)
    m = Toy(nnx.Rngs(0))
    before = leaves(m)
    for strict in (True, False):
        with pytest.raises(ConversionError) as e:
            load_torch_state(m, src, strict=strict)
        assert e.value.mismatched == [("blocks.1.weight", (3, 5), (5, 3), (2, 3))]
        msg = str(e.value)
        assert "blocks.1.weight" in msg and "(3, 5)" in msg and "(2, 3)" in msg
    after = leaves(m)
    for p in before:
        np.testing.assert_array_equal(before[p], after[p])


def test_all_problems_reported_at_once():
    src = random_torch_state()
    src["stray"] = np.zeros(1, np.float32)
    del src["A_log"]
    src["ln.bias"] = np.zeros(7, np.float32)
    with pytest.raises(ConversionError) as e:
        load_torch_state(Toy(nnx.Rngs(0)), src)
    assert e.value.unused == ["stray"] and e.value.missing == ["A_log"]
    assert [m[0] for m in e.value.mismatched] == ["ln.bias"]
    assert all(k in str(e.value) for k in ("stray", "A_log", "ln.bias"))
    assert isinstance(e.value, ValueError)


def test_non_strict_skips_unused_and_missing():
    src = random_torch_state()
    src["stray"] = np.zeros(1, np.float32)
    del src["A_log"]
    m = Toy(nnx.Rngs(0))
    keep = np.asarray(m.A_log.get_value())
    load_torch_state(m, src, strict=False)
    np.testing.assert_array_equal(m.A_log.get_value(), keep)
    np.testing.assert_array_equal(m.embed.embedding.get_value(), src["embed.weight"])


def test_ignore_rename_and_allow_missing():
    src = {f"model.{k}": v for k, v in random_torch_state().items()}
    src["model.unused_branch.0.weight"] = np.zeros((2, 2), np.float32)
    src["model.unused_branch.1.weight"] = np.zeros((2, 2), np.float32)
    src["model.renamed_inner.proj.weight"] = src.pop("model.legacy_name.proj.weight")
    src["model.renamed_inner.proj.bias"] = src.pop("model.legacy_name.proj.bias")
    del src["model.A_log"]
    m = load_torch_state(
        Toy(nnx.Rngs(0)),
        src,
        rename=[(r"^model\.", ""), (r"^renamed_inner\.", "legacy_name.")],
        ignore=[r"model\.unused_branch\..*"],
        allow_missing=[r"A_log"],
    )
    np.testing.assert_array_equal(
        m.inner.proj.kernel.get_value(), src["model.renamed_inner.proj.weight"].T
    )
    # ignore uses fullmatch on the ORIGINAL key: a pattern for the renamed key does not match.
    with pytest.raises(ConversionError) as e:
        load_torch_state(Toy(nnx.Rngs(0)), src, rename=[(r"^model\.", "")], ignore=[r"unused_branch\..*"])
    assert "model.unused_branch.0.weight" in e.value.unused


def test_rename_collision_raises():
    src = random_torch_state()
    src["copy.A_log"] = src["A_log"]
    with pytest.raises(ConversionError, match="copy.A_log"):
        load_torch_state(Toy(nnx.Rngs(0)), src, rename=[(r"^copy\.", "")])


def test_float64_source_keeps_target_dtype_unless_asked():
    src = random_torch_state(dtype=np.float64)
    m = load_torch_state(Toy(nnx.Rngs(0)), src)
    assert m.attn.in_proj.kernel.get_value().dtype == jnp.float32
    np.testing.assert_allclose(m.A_log.get_value(), src["A_log"].astype(np.float32), rtol=0)
    with jax.enable_x64(True):
        m64 = load_torch_state(Toy(nnx.Rngs(0)), src, dtype=jnp.float64)
        assert m64.A_log.get_value().dtype == jnp.float64
        np.testing.assert_array_equal(m64.A_log.get_value(), src["A_log"])


def test_num_batches_tracked_is_optional():
    src = {k: v for k, v in random_torch_state().items() if "num_batches" not in k}
    load_torch_state(Toy(nnx.Rngs(0)), src)  # neither required nor reported


def test_load_into_abstract_module():
    src = random_torch_state()
    abstract = nnx.eval_shape(lambda: Toy(nnx.Rngs(0)))
    m = load_torch_state(abstract, src)
    np.testing.assert_array_equal(m.blocks[0].kernel.get_value(), src["blocks.0.weight"].T)


def test_sharding_is_kept():
    devices = np.array(jax.devices()[:2])
    mesh = jax.sharding.Mesh(devices, ("data",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    m = Toy(nnx.Rngs(0))
    m.A_log.set_value(jax.device_put(m.A_log.get_value(), sharding))
    load_torch_state(m, random_torch_state())
    assert m.A_log.get_value().sharding == sharding


def test_bad_hooks_are_reported():
    class Dup(nnx.Module):
        def __init__(self, rngs):
            self.a = nnx.Linear(2, 2, rngs=rngs)
            self.b = nnx.Param(jnp.zeros(2))

        def torch_params(self):
            return {"a.bias": ("b", None)}  # clashes with the Linear's own "a.bias"

    with pytest.raises(ValueError, match="a.bias"):
        torch_param_table(Dup(nnx.Rngs(0)))

    class Broken(nnx.Module):
        def __init__(self):
            self.w = nnx.Param(jnp.zeros(2))

        def torch_params(self):
            return {"weight": (("nope",), None)}

    with pytest.raises(ValueError, match="nope"):
        torch_param_table(Broken())

    class OneWay(nnx.Module):
        def __init__(self):
            self.w = nnx.Param(jnp.zeros((2, 3)))

        def torch_params(self):
            return {"weight": ("w", lambda x: x.T)}  # plain callable: load only

    m = load_torch_state(OneWay(), {"weight": np.ones((3, 2), np.float32)})
    assert m.w.get_value().shape == (2, 3)
    with pytest.raises(ValueError, match="inverse"):
        torch_state_dict(m)


def test_state_dict_from_safetensors(tmp_path):
    from safetensors.numpy import save_file

    src = {k: v for k, v in random_torch_state().items() if v.ndim}
    path = tmp_path / "w.safetensors"
    save_file(src, str(path))
    loaded = state_dict_from_file(path)
    assert loaded.keys() == src.keys()
    load_torch_state(Toy(nnx.Rngs(0)), loaded)
    with pytest.raises(ConversionError, match="unknown checkpoint format"):
        state_dict_from_file(tmp_path / "w.npz")


@pytest.mark.torch
def test_state_dict_from_pth_refuses_pickled_objects(tmp_path):
    torch = pytest.importorskip("torch")
    src = {k: torch.from_numpy(v) for k, v in random_torch_state().items()}
    torch.save(src, tmp_path / "w.pth")
    load_torch_state(Toy(nnx.Rngs(0)), state_dict_from_file(tmp_path / "w.pth"))
    torch.save({"model": src}, tmp_path / "nested.pth")
    assert state_dict_from_file(tmp_path / "nested.pth", key="model").keys() == src.keys()
    torch.save({"obj": Transform("x", abs)}, tmp_path / "evil.pth")  # arbitrary pickled object
    with pytest.raises(ConversionError, match="weights_only"):
        state_dict_from_file(tmp_path / "evil.pth")
