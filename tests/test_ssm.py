"""Selective scans and Mamba mixers against plain recurrences (no torch needed)."""

import contextlib
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.extend import core as jex_core

from mambaplace_jax.nn import ssm
from mambaplace_jax.convert import ConversionError, load_torch_state
from mambaplace_jax.nn.mamba import Mamba, Mamba2

MODES = ssm.SCAN_MODES
TOL = {np.float32: 1e-5, np.float64: 1e-10}


def _x64(dtype):
    return jax.enable_x64(True) if dtype == np.float64 else contextlib.nullcontext()


# ----------------------------------------------------------------------------- references


def _s6_numpy(x, delta, A, B, C, D, *, reverse=False, mask=None):
    """Plain float64 loop of h_t = exp(delta_t A) h_{t-1} + delta_t B_t x_t; masked steps skip."""
    x, delta, A, B, C, D = (np.asarray(v, np.float64) for v in (x, delta, A, B, C, D))
    batch, length, d = x.shape
    h = np.zeros((batch, d, A.shape[1]))
    y = np.zeros_like(x)
    for t in range(length - 1, -1, -1) if reverse else range(length):
        upd = np.exp(delta[:, t, :, None] * A) * h + (delta[:, t] * x[:, t])[:, :, None] * B[:, t, None, :]
        h = upd if mask is None else np.where(mask[:, t, None, None], upd, h)
        y[:, t] = np.einsum("bdn,bn->bd", h, C[:, t]) + D * x[:, t]
    return y


def _ssd_numpy(x, dt, A, B, C, D, *, reverse=False, mask=None):
    """Plain float64 loop for the scalar-decay-per-head (Mamba-2) recurrence."""
    x, dt, A, B, C, D = (np.asarray(v, np.float64) for v in (x, dt, A, B, C, D))
    batch, length, nheads, headdim = x.shape
    rep = nheads // B.shape[2]
    B, C = np.repeat(B, rep, axis=2), np.repeat(C, rep, axis=2)
    h = np.zeros((batch, nheads, headdim, B.shape[-1]))
    y = np.zeros_like(x)
    for t in range(length - 1, -1, -1) if reverse else range(length):
        a = np.exp(dt[:, t] * A)[:, :, None, None]
        upd = a * h + (dt[:, t, :, None] * x[:, t])[..., None] * B[:, t, :, None, :]
        h = upd if mask is None else np.where(mask[:, t, None, None, None], upd, h)
        y[:, t] = np.einsum("bhpn,bhn->bhp", h, C[:, t]) + D[:, None] * x[:, t]
    return y


def _loop_jnp(step_fn, state0, inputs, reverse):
    """Unrolled Python loop over time (differentiable reference for the gradients)."""
    length = inputs[0].shape[1]
    h, ys = state0, [None] * length
    for t in range(length - 1, -1, -1) if reverse else range(length):
        y, h = step_fn(h, *(v[:, t] for v in inputs))
        ys[t] = y
    return jnp.stack(ys, axis=1)


def _s6_inputs(rng, dtype, batch=2, length=7, d=3, n=4):
    x = rng.normal(size=(batch, length, d))
    delta = np.log1p(np.exp(rng.normal(size=(batch, length, d))))  # softplus > 0
    A = -np.exp(rng.normal(size=(d, n)))
    B, C = rng.normal(size=(batch, length, n)), rng.normal(size=(batch, length, n))
    D = rng.normal(size=(d,))
    return tuple(v.astype(dtype) for v in (x, delta, A, B, C, D))


def _ssd_inputs(rng, dtype, batch=2, length=6, nheads=4, headdim=3, ngroups=2, n=5):
    x = rng.normal(size=(batch, length, nheads, headdim))
    dt = np.log1p(np.exp(rng.normal(size=(batch, length, nheads))))
    A = -np.exp(rng.normal(size=(nheads,)))
    B = rng.normal(size=(batch, length, ngroups, n))
    C = rng.normal(size=(batch, length, ngroups, n))
    D = rng.normal(size=(nheads,))
    return tuple(v.astype(dtype) for v in (x, dt, A, B, C, D))


# ----------------------------------------------------------------------------- scans


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_s6_forward_matches_numpy(mode, reverse, dtype):
    args = _s6_inputs(np.random.default_rng(0), dtype)
    with _x64(dtype):
        y = jax.jit(lambda *a: ssm.selective_scan(*a, mode=mode, reverse=reverse))(*args)
        assert y.dtype == dtype
        np.testing.assert_allclose(y, _s6_numpy(*args, reverse=reverse), rtol=TOL[dtype], atol=TOL[dtype])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_ssd_forward_matches_numpy(mode, reverse, dtype):
    args = _ssd_inputs(np.random.default_rng(1), dtype)
    with _x64(dtype):
        y = jax.jit(lambda *a: ssm.selective_scan_ssd(*a, mode=mode, reverse=reverse))(*args)
        assert y.dtype == dtype and y.shape == args[0].shape
        np.testing.assert_allclose(y, _ssd_numpy(*args, reverse=reverse), rtol=TOL[dtype], atol=TOL[dtype])


def _grads(fn, args, weight):
    return jax.jit(jax.grad(lambda *a: jnp.sum(fn(*a) * weight), argnums=tuple(range(len(args)))))(*args)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("variant", ["s6", "ssd"])
def test_gradients_match_python_loop(variant, reverse, dtype):
    rng = np.random.default_rng(2)
    if variant == "s6":
        args, scan, step = _s6_inputs(rng, dtype), ssm.selective_scan, ssm.selective_scan_step
        state_shape = lambda x, A: (x.shape[0], x.shape[2], A.shape[1])  # noqa: E731
    else:
        args, scan, step = _ssd_inputs(rng, dtype), ssm.selective_scan_ssd, ssm.selective_scan_ssd_step
        state_shape = lambda x, A: (*x.shape[:1], *x.shape[2:], args[3].shape[-1])  # noqa: E731
    weight = rng.normal(size=args[0].shape).astype(dtype)
    with _x64(dtype):

        def loop(x, delta, A, B, C, D):
            h0 = jnp.zeros(state_shape(x, A), dtype)
            return _loop_jnp(lambda h, *v: step(h, v[0], v[1], A, v[2], v[3], D), h0, (x, delta, B, C), reverse)

        want = _grads(loop, args, weight)
        for mode in MODES:
            for checkpoint in (False, True) if not reverse else (False,):
                got = _grads(lambda *a: scan(*a, mode=mode, reverse=reverse, checkpoint=checkpoint), args, weight)
                for g, w in zip(got, want, strict=True):
                    np.testing.assert_allclose(g, w, rtol=TOL[dtype], atol=TOL[dtype])


def _s6_jnp(x, delta, A, B, C, D, *, reverse=False, mask=None):
    """_s6_numpy in jnp (unrolled, so jax.grad of it is plain autodiff of the recurrence)."""
    h, ys = jnp.zeros((x.shape[0], x.shape[2], A.shape[1]), x.dtype), [None] * x.shape[1]
    for t in range(x.shape[1] - 1, -1, -1) if reverse else range(x.shape[1]):
        upd = jnp.exp(delta[:, t, :, None] * A) * h + (delta[:, t] * x[:, t])[:, :, None] * B[:, t, None, :]
        h = upd if mask is None else jnp.where(mask[:, t, None, None], upd, h)
        ys[t] = jnp.einsum("bdn,bn->bd", h, C[:, t]) + D * x[:, t]
    return jnp.stack(ys, 1)


def _ssd_jnp(x, dt, A, B, C, D, *, reverse=False, mask=None):
    """_ssd_numpy in jnp."""
    rep = x.shape[2] // B.shape[2]
    B, C = jnp.repeat(B, rep, axis=2), jnp.repeat(C, rep, axis=2)
    h, ys = jnp.zeros((*x.shape[:1], *x.shape[2:], B.shape[-1]), x.dtype), [None] * x.shape[1]
    for t in range(x.shape[1] - 1, -1, -1) if reverse else range(x.shape[1]):
        a = jnp.exp(dt[:, t] * A)[:, :, None, None]
        upd = a * h + (dt[:, t, :, None] * x[:, t])[..., None] * B[:, t, :, None, :]
        h = upd if mask is None else jnp.where(mask[:, t, None, None, None], upd, h)
        ys[t] = jnp.einsum("bhpn,bhn->bhp", h, C[:, t]) + D[:, None] * x[:, t]
    return jnp.stack(ys, 1)


@pytest.mark.parametrize(
    ("variant", "reverse", "masked", "dtype"),
    [(v, r, r, np.float64) for v in ("s6", "ssd") for r in (False, True)]
    + [(v, True, True, np.float32) for v in ("s6", "ssd")]
    + [("s6", False, True, np.float64), ("ssd", True, False, np.float64)],
)
def test_custom_vjp_matches_autodiff_across_chunks(variant, reverse, masked, dtype, monkeypatch):
    """The hand-written backward against jax.grad of the plain recurrence over L = 10 steps and 3
    batch rows: 4 chunks of 3 (2 padded steps) in sequential mode, in batch blocks of 2 (one
    padded row); 3 chunks of 4 in associative mode, their backward 2 chunks at a time (so a
    remainder group of 1) and one at a time, one row per block; chunks of 1, rows together."""
    rng = np.random.default_rng(6)
    if variant == "s6":
        args, scan, ref = _s6_inputs(rng, dtype, 3, length=10), ssm.selective_scan, _s6_jnp
    else:
        args, scan, ref = _ssd_inputs(rng, dtype, 3, length=10), ssm.selective_scan_ssd, _ssd_jnp
    mask = None
    if masked:
        mask = rng.random(args[0].shape[:2]) > 0.4
        mask[:, 0] = mask[:, -1] = False  # masked ends, as with left/right padding
        mask = jnp.asarray(mask)
    weight = rng.normal(size=args[0].shape).astype(dtype)
    with _x64(dtype):
        want = _grads(lambda *a: ref(*a, reverse=reverse, mask=mask), args, weight)
        for chunk, mode, group, rows in [
            (3, "sequential", 1, 2), (4, "associative", 2, 1), (1, "associative", 1, 99)
        ]:
            monkeypatch.setattr(ssm, "_CHUNK", chunk)
            monkeypatch.setattr(ssm, "_assoc_group", lambda group=group: group)
            monkeypatch.setattr(ssm, "_rows_per_block", lambda _, rows=rows: rows)
            got = _grads(lambda *a: scan(*a, mode=mode, reverse=reverse, mask=mask), args, weight)
            for name, g, w in zip("x delta A B C D".split(), got, want, strict=True):
                assert g.dtype == dtype
                np.testing.assert_allclose(
                    g, w, rtol=TOL[dtype], atol=TOL[dtype], err_msg=f"chunk {chunk} {mode} rows {rows} d{name}"
                )


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("variant", ["s6", "ssd"])
def test_lengths_end_rows_and_match_autodiff(variant, reverse, monkeypatch):
    """``lengths`` against jax.grad of the plain recurrence with those steps masked and their
    outputs D x_t, fp64: 5 rows of lengths 10, 0, 4, 7, 1 (sorted into blocks of 2, one padded
    row) and holes in the mask too, L = 10 in chunks of 3 (chunks wholly and partly past a
    block's longest row), both modes, and with ``checkpoint``."""
    rng = np.random.default_rng(8)
    if variant == "s6":
        args, scan, ref = _s6_inputs(rng, np.float64, 5, length=10), ssm.selective_scan, _s6_jnp
    else:
        args, scan, ref = _ssd_inputs(rng, np.float64, 5, length=10), ssm.selective_scan_ssd, _ssd_jnp
    lengths = jnp.asarray([10, 0, 4, 7, 1])
    live = np.arange(10) < np.asarray(lengths)[:, None]
    holes = rng.random(live.shape) > 0.3
    weight = rng.normal(size=args[0].shape)
    monkeypatch.setattr(ssm, "_CHUNK", 3)
    monkeypatch.setattr(ssm, "_rows_per_block", lambda _: 2)
    with jax.enable_x64(True):
        for mask in (None, jnp.asarray(holes)):
            def want_fn(*a, mask=mask):
                y = ref(*a, reverse=reverse, mask=live if mask is None else live & mask)
                skip = a[-1] * a[0] if variant == "s6" else a[-1][:, None] * a[0]
                return jnp.where(live.reshape(live.shape + (1,) * (y.ndim - 2)), y, skip)
            want = _grads(want_fn, args, weight)
            for mode, ck in [(m, False) for m in MODES] + [("sequential", True)]:
                got = _grads(lambda *a: scan(*a, mode=mode, reverse=reverse, checkpoint=ck, mask=mask,
                                             lengths=lengths), args, weight)
                for name, g, w in zip("x delta A B C D".split(), got, want, strict=True):
                    np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-10, err_msg=f"{mode} {ck} d{name}")
                y = jax.jit(lambda *a: scan(*a, mode=mode, reverse=reverse, mask=mask, lengths=lengths))(*args)
                np.testing.assert_allclose(y, want_fn(*args), rtol=1e-10, atol=1e-10, err_msg=mode)


@pytest.mark.parametrize("variant", ["s6", "ssd"])
def test_sequential_mode_does_not_run_steps_past_the_lengths(variant, monkeypatch):
    """Inputs past every row's length are NaN: had those steps run (even as no-ops, dt = 0), the
    state would be NaN (0 * NaN). Forward and backward, several chunks and batch blocks."""
    rng = np.random.default_rng(9)
    args = _s6_inputs(rng, np.float32, 4, length=10) if variant == "s6" else _ssd_inputs(rng, np.float32, 4, length=10)
    scan = ssm.selective_scan if variant == "s6" else ssm.selective_scan_ssd
    lengths = jnp.asarray([6, 5, 6, 4])  # blocks of 2 after sorting: (4, 5) and (6, 6)
    poisoned = [v.copy() for v in args]
    for v in (poisoned[0], poisoned[1], poisoned[3], poisoned[4]):  # x, delta, B, C
        v[:, 6:] = np.nan
    monkeypatch.setattr(ssm, "_CHUNK", 3)
    monkeypatch.setattr(ssm, "_rows_per_block", lambda _: 2)
    live = np.arange(10) < np.asarray(lengths)[:, None]
    fn = lambda *a: scan(*a, mode="sequential", lengths=lengths)  # noqa: E731
    y = jax.jit(fn)(*poisoned)
    np.testing.assert_allclose(y[live], jax.jit(fn)(*args)[live], rtol=1e-6, atol=1e-6)
    weight = jnp.asarray(live.reshape(live.shape + (1,) * (args[0].ndim - 2)), np.float32)
    grads = _grads(lambda *a: jnp.where(weight > 0, fn(*a), 0.0), poisoned, weight)
    # dD, outside the scan, sums 0 * x over the NaN steps too; dA sums over every step the scan ran
    assert all(np.isfinite(g[live] if g.ndim > 2 else g).all() for g in grads[:5])


def test_lengths_must_be_one_integer_per_row():
    args = _s6_inputs(np.random.default_rng(10), np.float32, 3, length=5)
    for bad in (jnp.asarray([[2], [3], [4]]), jnp.asarray([2, 3]), jnp.asarray([2.0, 3.0, 4.0])):
        with pytest.raises(ValueError, match=r"lengths must be \(3,\) integers"):
            ssm.selective_scan(*args, lengths=bad)


def _eqns(jaxpr):
    """Every equation of ``jaxpr``, those of loop bodies and custom rules included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for param in eqn.params.values():
            for sub in param if isinstance(param, (list, tuple)) else (param,):
                if isinstance(sub, jex_core.ClosedJaxpr):
                    yield from _eqns(sub.jaxpr)
                elif isinstance(sub, jex_core.Jaxpr):
                    yield from _eqns(sub)


def _largest_array(jaxpr) -> int:
    """Elements of the largest value any equation of ``jaxpr`` makes, loop bodies included."""
    outs = [v for e in _eqns(jaxpr) for v in e.outvars if hasattr(v.aval, "shape")]
    return max([0] + [math.prod(v.aval.shape) for v in outs])


@pytest.mark.parametrize("mode", MODES)
def test_backward_never_builds_whole_length_states(mode):
    """The states are recomputed chunk by chunk in backward: no value in the fwd+bwd program has
    a quarter of the (B, L, D, N) states' elements (autodiff through the plain scans, before the
    custom VJP, stored all of them)."""
    rng = np.random.default_rng(7)
    args = _s6_inputs(rng, np.float32, batch=1, length=256, d=8, n=8)
    sargs = _ssd_inputs(rng, np.float32, batch=1, length=256, nheads=2, headdim=4, ngroups=1, n=8)
    for fn, a, states in [(ssm.selective_scan, args, 256 * 8 * 8), (ssm.selective_scan_ssd, sargs, 256 * 2 * 4 * 8)]:
        grad = jax.grad(lambda *v, fn=fn: jnp.sum(fn(*v, mode=mode)), argnums=tuple(range(6)))
        assert _largest_array(jax.make_jaxpr(grad)(*a).jaxpr) <= states // 4


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_masked_steps_keep_state(mode, reverse):
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        args = _s6_inputs(rng, np.float64, length=9)
        mask = rng.random(args[0].shape[:2]) > 0.4
        mask[:, 0] = False  # a masked first step must leave h_0 = 0
        scan = jax.jit(ssm.selective_scan, static_argnames=("mode", "reverse"))
        y = scan(*args, mode=mode, reverse=reverse, mask=jnp.asarray(mask))
        np.testing.assert_allclose(y, _s6_numpy(*args, reverse=reverse, mask=mask), rtol=1e-10, atol=1e-10)
        # Real steps equal a scan over the compressed sequence (here for batch row 0).
        keep = mask[0]
        sub = [v[:1, keep] if v.ndim == 3 else v for v in args]
        np.testing.assert_allclose(
            y[0, keep], scan(*sub, mode=mode, reverse=reverse)[0], rtol=1e-10, atol=1e-10
        )
        sargs = _ssd_inputs(rng, np.float64)
        smask = rng.random(sargs[0].shape[:2]) > 0.4
        scan_ssd = jax.jit(ssm.selective_scan_ssd, static_argnames=("mode", "reverse"))
        y = scan_ssd(*sargs, mode=mode, reverse=reverse, mask=jnp.asarray(smask))
        np.testing.assert_allclose(y, _ssd_numpy(*sargs, reverse=reverse, mask=smask), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("mode", MODES)
def test_mask_before_exp_gives_finite_gradients(mode):
    x, delta, A, B, C, D = _s6_inputs(np.random.default_rng(4), np.float32)
    mask = np.ones(x.shape[:2], bool)
    mask[:, 3:5] = False
    delta = delta.copy()
    delta[:, 3:5] = -1e30  # garbage at padded steps: exp(delta*A) would overflow to inf
    grads = _grads(
        lambda *a: ssm.selective_scan(*a, mode=mode, mask=jnp.asarray(mask)), (x, delta, A, B, C, D), 1.0
    )
    for g in grads:
        assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(grads[1][:, 3:5], 0.0)


@pytest.mark.parametrize("mode", MODES)
def test_low_precision_inputs_scan_in_float32(mode):
    args = _s6_inputs(np.random.default_rng(5), np.float32, length=16)
    low = tuple(jnp.asarray(v, jnp.bfloat16) for v in args)
    scan = jax.jit(ssm.selective_scan, static_argnames="mode")
    y = scan(*low, mode=mode)
    assert y.dtype == jnp.bfloat16
    want = scan(*(v.astype(jnp.float32) for v in low), mode=mode)
    # Only the final cast rounds: the result is the float32 result rounded to bfloat16.
    np.testing.assert_array_equal(np.asarray(y, np.float32), np.asarray(want.astype(jnp.bfloat16), np.float32))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 13, 16])
def test_sum_halves_is_a_sum_over_any_length(n):
    v = np.random.default_rng(n).normal(size=(2, n, 3, n))
    for axis in (1, -1, 0):
        got = ssm._sum_halves(jnp.asarray(v), axis)
        np.testing.assert_allclose(np.asarray(got), v.sum(axis), rtol=1e-5, atol=1e-5)


def test_exp_f32_is_exp_to_two_ulp():
    v = np.concatenate([np.linspace(-87.3, 88.37, 1_000_001, dtype=np.float32),
                        np.float32([-1e-30, -0.0, 1e-30, -3e-8, 5e-8])])
    got = np.asarray(jax.jit(ssm._exp_f32)(jnp.asarray(v)), np.float64)
    want = np.exp(v.astype(np.float64))
    assert np.max(np.abs(got / want - 1)) < 2 * 2.0**-24  # measured 8.2e-8, as XLA's exp
    assert ssm._exp_f32(jnp.float32(0.0)) == 1.0  # dt = 0: decay exactly 1
    edges = np.asarray(ssm._exp_f32(jnp.float32([np.nan, -np.inf, -200.0, np.inf, 200.0])))
    assert np.isnan(edges[0])  # NaN is not clipped away
    bounds = np.float32([ssm._EXP_LO] * 2 + [ssm._EXP_HI] * 2).astype(np.float64)
    np.testing.assert_allclose(edges[1:], np.exp(bounds), rtol=2 * 2.0**-24)  # saturates there
    v = jnp.float32([-3.0, -0.5, 0.0, 2.0])
    np.testing.assert_allclose(jax.vmap(jax.grad(ssm._exp_f32))(v), np.exp(np.float64(v)), rtol=2e-7)


def test_decay_uses_exp_f32_on_cpu_in_float32_only():
    def prims(dt, A):
        jaxpr = jax.make_jaxpr(functools.partial(ssm._decay, ssm._S6))(dt, A).jaxpr
        return {e.primitive.name for e in _eqns(jaxpr)}

    dt, A = jnp.full((2, 4), 0.3), -jnp.ones((3, 4))
    assert "exp" not in prims(dt, A) and "custom_jvp_call" in prims(dt, A)
    with jax.enable_x64(True):
        assert "exp" in prims(dt.astype(jnp.float64), A.astype(jnp.float64))


def test_default_mode_and_bad_mode():
    assert ssm.default_scan_mode("cpu") == "sequential"
    assert ssm.default_scan_mode("gpu") == ssm.default_scan_mode("tpu") == "associative"
    with pytest.raises(ValueError, match="unknown scan mode"):
        ssm.selective_scan(*_s6_inputs(np.random.default_rng(0), np.float32), mode="parallel")


# ----------------------------------------------------------------------------- mixers


@functools.cache
def _mamba_split(kind):
    # Eager init is slow on a loaded 2-core machine; build each kind once and re-merge.
    if kind == "mamba":
        m = Mamba(16, d_state=8, d_conv=4, expand=2, rngs=nnx.Rngs(0))
    else:
        m = Mamba2(16, d_state=8, d_conv=4, expand=2, headdim=8, ngroups=2, rngs=nnx.Rngs(0))
    return nnx.split(m)


def _mamba(kind, mode=None, seed=None):
    """A tiny mixer; with ``seed``, every parameter (A_log, D, norm weight, biases) is perturbed
    so that no term hides behind an identity init."""
    graphdef, state = _mamba_split(kind)
    if seed is not None:
        rng = np.random.default_rng(seed)
        state = jax.tree.map(lambda v: v + 0.3 * rng.normal(size=v.shape).astype(v.dtype), state)
    m = nnx.merge(graphdef, state)
    m.scan_mode = mode
    return m


def _apply(module, x, mask=None):
    """Jitted forward (one compile instead of many eager ops)."""
    graphdef, state = nnx.split(module)
    return jax.jit(lambda s, x, mask: nnx.merge(graphdef, s)(x, mask=mask))(state, x, mask)


@pytest.mark.parametrize("kind", ["mamba", "mamba2"])
def test_step_reproduces_forward(kind):
    m = _mamba(kind, "sequential", seed=0)
    x = jax.random.normal(jax.random.key(1), (2, 11, 16))
    y = _apply(m, x)
    step = nnx.jit(lambda m, x_t, c: m.step(x_t, c))
    cache, ys = m.init_cache(2), []
    for t in range(x.shape[1]):
        y_t, cache = step(m, x[:, t], cache)
        ys.append(y_t)
    np.testing.assert_allclose(jnp.stack(ys, 1), y, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", ["mamba", "mamba2"])
def test_modes_agree_in_module_forward_and_grad(kind):
    x = jax.random.normal(jax.random.key(2), (2, 10, 16))
    outs = []
    for mode in MODES:
        m = _mamba(kind, mode, seed=1)
        graphdef, params = nnx.split(m)

        def loss(p, x):
            return jnp.sum(nnx.merge(graphdef, p)(x) ** 2)

        outs.append(jax.jit(jax.value_and_grad(loss))(params, x))
    (l0, g0), (l1, g1) = outs
    np.testing.assert_allclose(l0, l1, rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), g0, g1)


@pytest.mark.parametrize("kind", ["mamba", "mamba2"])
def test_right_padding_mask_equals_unpadded_run(kind):
    m = _mamba(kind, seed=2)
    x = jax.random.normal(jax.random.key(3), (2, 9, 16))
    lengths = np.array([9, 5])
    mask = np.arange(9)[None] < lengths[:, None]
    y = _apply(m, x, jnp.asarray(mask))
    np.testing.assert_allclose(y[0], _apply(m, x[:1])[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y[1, :5], _apply(m, x[1:, :5])[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(y[1, 5:], 0.0)


def test_mamba_reference_init():
    m = _mamba("mamba")
    assert m.dt_rank == 1 and m.d_inner == 32
    np.testing.assert_allclose(m.A_log[...], np.log(np.tile(np.arange(1, 9), (32, 1))), rtol=1e-7)
    np.testing.assert_array_equal(m.D[...], 1.0)
    dt = jax.nn.softplus(m.dt_proj.bias[...])
    assert np.all(dt >= 1e-3 * (1 - 1e-5)) and np.all(dt <= 0.1 * (1 + 1e-5))
    assert np.abs(m.dt_proj.kernel[...]).max() <= 1.0  # dt_rank ** -0.5
    assert m.conv1d.kernel.shape == (4, 1, 32) and np.abs(m.conv1d.kernel[...]).max() <= 0.5
    assert np.abs(m.in_proj.kernel[...]).max() <= 16**-0.5  # torch default uniform(1/sqrt(fan_in))
    m2 = _mamba("mamba2")
    assert m2.nheads == 4 and m2.conv_dim == 32 + 2 * 2 * 8
    assert m2.in_proj.kernel.shape == (16, 32 + m2.conv_dim + 4)
    a = np.exp(m2.A_log[...])
    assert np.all((a >= 1) & (a <= 16))
    dt = jax.nn.softplus(m2.dt_bias[...])
    assert np.all(dt >= 1e-3 * (1 - 1e-5)) and np.all(dt <= 0.1 * (1 + 1e-5))
    np.testing.assert_array_equal(m2.norm.weight[...], 1.0)


def test_mamba_loads_through_the_converter_strictly_and_transposed():
    m = Mamba(16, d_state=4, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(0)
    sd = {
        "in_proj.weight": rng.normal(size=(64, 16)),
        "conv1d.weight": rng.normal(size=(32, 1, 4)),
        "conv1d.bias": rng.normal(size=(32,)),
        "x_proj.weight": rng.normal(size=(1 + 8, 32)),
        "dt_proj.weight": rng.normal(size=(32, 1)),
        "dt_proj.bias": rng.normal(size=(32,)),
        "A_log": rng.normal(size=(32, 4)),
        "D": rng.normal(size=(32,)),
        "out_proj.weight": rng.normal(size=(16, 32)),
    }
    sd = {k: v.astype(np.float32) for k, v in sd.items()}
    load_torch_state(m, sd)
    np.testing.assert_array_equal(m.in_proj.kernel[...], sd["in_proj.weight"].T)
    np.testing.assert_array_equal(m.conv1d.kernel[:, 0, :], sd["conv1d.weight"][:, 0, :].T)
    with pytest.raises(ConversionError, match="missing") as e:
        load_torch_state(m, {k: v for k, v in sd.items() if k != "D"})
    assert e.value.missing == ["D"]
    with pytest.raises(ConversionError) as e:
        load_torch_state(m, {**sd, "D": np.zeros(31, np.float32)})
    assert [k for k, *_ in e.value.mismatched] == ["D"]
