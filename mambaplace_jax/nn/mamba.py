"""Mamba-1 and Mamba-2 mixers (no norm / residual wrappers; the models add those).

Parameter names and shapes mirror ``mamba_ssm`` / mambapy (Mamba-1) and ``mamba_ssm`` / HF
``Mamba2Mixer`` (Mamba-2), so a PyTorch state dict converts by the generic rules of
``nn.torch_state`` (``load_torch_state``), with no table of its own. Torch -> NNX:

* ``nn.Linear.weight`` (out, in) -> ``<name>.kernel`` (in, out): transpose.
* depthwise ``nn.Conv1d.weight`` (C, 1, K) -> ``conv1d.kernel`` (K, 1, C) of an
  ``nnx.Conv(C, C, (K,), feature_group_count=C, padding="CAUSAL")``: ``transpose(w, (2, 1, 0))``.
  torch pads K-1 on both sides and keeps the first L outputs; flax "CAUSAL" pads K-1 on the left.
  Both are cross-correlations (no kernel flip), so the outputs agree.
* every other tensor (biases, ``A_log``, ``D``, ``dt_bias``, ``norm.weight``) is copied as is.

Initialisation follows the references: Linear/Conv weights and the conv bias as torch's default
(uniform(+-1/sqrt(fan_in))), ``dt_proj.weight`` uniform(+-dt_rank^-0.5 * dt_scale), dt biases the
inverse softplus of a log-uniform dt in [dt_min, dt_max] floored at dt_init_floor, ``A_log``
log(1..N) (Mamba-1) or log U(1, 16) (Mamba-2), ``D`` ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import nnx

from mambaplace_jax.nn.ssm import (
    selective_scan,
    selective_scan_ssd,
    selective_scan_ssd_step,
    selective_scan_step,
)

Array = jax.Array


# ----------------------------------------------------------------------------- init helpers

# torch nn.Linear / nn.Conv1d default: kaiming_uniform(a=sqrt(5)) == uniform(+-1/sqrt(fan_in)).
_torch_default_kernel = nnx.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _uniform(bound: float) -> Callable:
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _dt_bias_init(dt_min: float, dt_max: float, floor: float) -> Callable:
    """inverse softplus of dt ~ log-uniform[dt_min, dt_max], dt >= floor (mamba_ssm init)."""

    def init(key, shape, dtype=jnp.float32):
        u = jax.random.uniform(key, shape, jnp.float32)
        dt = jnp.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = jnp.maximum(dt, floor)
        return (dt + jnp.log(-jnp.expm1(-dt))).astype(dtype)

    return init


def _causal_depthwise_conv(channels: int, d_conv: int, rngs: nnx.Rngs) -> nnx.Conv:
    # Holds conv1d's kernel and bias under torch's names; applied by _causal_conv / _conv_step.
    return nnx.Conv(
        channels,
        channels,
        kernel_size=(d_conv,),
        feature_group_count=channels,
        padding="CAUSAL",
        use_bias=True,
        kernel_init=_torch_default_kernel,
        bias_init=_uniform(1.0 / math.sqrt(d_conv)),  # fan_in = 1 * K
        rngs=rngs,
    )


def _causal_conv(conv: nnx.Conv, x: Array) -> Array:
    """The layer's causal depthwise conv over (B, L, C) as K shifted multiply-adds: what
    ``conv(x)`` computes, without XLA:CPU's generic convolution, which took ~20 % of the small
    coarse train step (forward and its two gradient convolutions) for this 4-tap filter."""
    kernel, taps = conv.kernel[:, 0, :], conv.kernel.shape[0]
    xp = jnp.pad(x, [(0, 0), (taps - 1, 0), (0, 0)])
    length = x.shape[1]
    out = sum(xp[:, k : k + length] * kernel[k] for k in range(taps))
    return out + conv.bias[...]


def _conv_step(conv: nnx.Conv, conv_state: Array, x_t: Array) -> tuple[Array, Array]:
    """Causal depthwise conv for one new step.

    Args:
      conv: the layer (kernel (K, 1, C), bias (C,)).
      conv_state: the previous K-1 inputs, (B, K-1, C), oldest first.
      x_t: the new input, (B, C).

    Returns:
      ``(out_t (B, C), new conv_state (B, K-1, C))``.
    """
    window = jnp.concatenate([conv_state, x_t[:, None, :].astype(conv_state.dtype)], axis=1)
    out = jnp.einsum("bkc,kc->bc", window, conv.kernel[:, 0, :]) + conv.bias[...]
    return out, window[:, 1:]


def _masked(v: Array, mask: Array | None) -> Array:
    return v if mask is None else jnp.where(mask[..., None], v, jnp.zeros((), v.dtype))


def _lengths(mask: Array | None) -> Array | None:
    """Each row's steps up to its last real one: the scan need not run past them, since the
    mixer zeroes the outputs there (its later ops are per position)."""
    if mask is None:
        return None
    return jnp.max(jnp.where(mask, jnp.arange(1, mask.shape[1] + 1), 0), axis=1)


# ----------------------------------------------------------------------------- Mamba-1


class Mamba(nnx.Module):
    """Mamba-1 mixer (``mamba_ssm.modules.mamba_simple.Mamba`` / mambapy ``MambaBlock``).

    ``x -> in_proj -> (x, z)``; ``x -> causal depthwise conv -> SiLU``; ``x_proj(x) -> (dt_low, B,
    C)``; ``delta = softplus(dt_proj(dt_low))``; ``y = selective_scan(x, delta, -exp(A_log), B, C,
    D)``; ``out = out_proj(y * SiLU(z))``.

    Parameters (NNX path, shape; the torch name is the path, see the module docstring), with
    ED = expand * d_model, R = dt_rank, N = d_state, K = d_conv: ``in_proj.kernel`` (d_model, 2 ED), ``conv1d.kernel``
    (K, 1, ED), ``conv1d.bias`` (ED,), ``x_proj.kernel`` (ED, R + 2N), ``dt_proj.kernel`` (R, ED),
    ``dt_proj.bias`` (ED,), ``A_log`` (ED, N), ``D`` (ED,), ``out_proj.kernel`` (ED, d_model).
    """


    def __init__(
        self,
        d_model: int,
        *,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | str = "auto",
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        dt_scale: float = 1.0,
        scan_mode: str | None = None,
        rngs: nnx.Rngs,
    ):
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = expand * d_model
        self.dt_rank = math.ceil(d_model / 16) if dt_rank == "auto" else int(dt_rank)
        self.scan_mode = scan_mode
        ed = self.d_inner

        def linear(n_in, n_out, **kw):
            kw.setdefault("kernel_init", _torch_default_kernel)
            return nnx.Linear(n_in, n_out, rngs=rngs, **kw)

        self.in_proj = linear(d_model, 2 * ed, use_bias=False)
        self.conv1d = _causal_depthwise_conv(ed, d_conv, rngs)
        self.x_proj = linear(ed, self.dt_rank + 2 * d_state, use_bias=False)
        self.dt_proj = linear(
            self.dt_rank,
            ed,
            use_bias=True,
            kernel_init=_uniform(self.dt_rank**-0.5 * dt_scale),
            bias_init=_dt_bias_init(dt_min, dt_max, dt_init_floor),
        )
        # S4D-real: A = -(1..N) per channel.
        self.A_log = nnx.Param(jnp.log(jnp.tile(jnp.arange(1, d_state + 1, dtype=jnp.float32), (ed, 1))))
        self.D = nnx.Param(jnp.ones((ed,), jnp.float32))
        self.out_proj = linear(ed, d_model, use_bias=False)

    def _ssm_inputs(self, x: Array) -> tuple[Array, Array, Array, Array]:
        # x (..., ED) -> delta (..., ED), A (ED, N), B, C (..., N)
        dt_low, B, C = jnp.split(self.x_proj(x), [self.dt_rank, self.dt_rank + self.d_state], axis=-1)
        delta = jax.nn.softplus(self.dt_proj(dt_low))
        A = -jnp.exp(self.A_log[...])
        return delta, A, B, C

    def __call__(
        self,
        x: Array,
        *,
        mask: Array | None = None,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> Array:
        """Mix a sequence.

        Args:
          x: (B, L, d_model).
          mask: optional (B, L) bool, True = real token. Padded inputs are zeroed before the
            projection and after the conv (as HF does), their scan steps leave the state
            unchanged and their outputs are 0; the scan stops at each row's last real token
            (``selective_scan``'s ``lengths``). With right padding, the real positions equal
            the unpadded run. ``None`` is the released MambaPlace behaviour (no masking).
          train, rng: accepted for the project's call convention; the mixer has no dropout.

        Returns:
          (B, L, d_model).
        """
        del train, rng
        x = _masked(x, mask)
        xi, z = jnp.split(self.in_proj(x), 2, axis=-1)
        xi = _masked(jax.nn.silu(_causal_conv(self.conv1d, xi)), mask)
        delta, A, B, C = self._ssm_inputs(xi)
        y = selective_scan(xi, delta, A, B, C, self.D[...], mode=self.scan_mode, mask=mask,
                           lengths=_lengths(mask))
        return _masked(self.out_proj(y * jax.nn.silu(z)), mask)

    def init_cache(self, batch: int, dtype=jnp.float32) -> tuple[Array, Array]:
        """Zero cache: ``(conv_state (B, K-1, ED), ssm_state (B, ED, N))``."""
        return (
            jnp.zeros((batch, self.d_conv - 1, self.d_inner), dtype),
            jnp.zeros((batch, self.d_inner, self.d_state), jnp.result_type(dtype, jnp.float32)),
        )

    def step(self, x_t: Array, cache: tuple[Array, Array]) -> tuple[Array, tuple[Array, Array]]:
        """One token of the recurrent form; stepping through a sequence equals ``__call__``.

        Args:
          x_t: (B, d_model).
          cache: ``(conv_state (B, K-1, ED), ssm_state (B, ED, N))`` from ``init_cache`` or a
            previous step. (mambapy orders its cache ``(h (B, ED, N), inputs (B, ED, K-1))``.)

        Returns:
          ``(y_t (B, d_model), new cache)``.
        """
        conv_state, h = cache
        xi, z = jnp.split(self.in_proj(x_t), 2, axis=-1)
        xc, conv_state = _conv_step(self.conv1d, conv_state, xi)
        xc = jax.nn.silu(xc)
        delta, A, B, C = self._ssm_inputs(xc)
        y, h = selective_scan_step(h, xc, delta, A, B, C, self.D[...])
        return self.out_proj(y * jax.nn.silu(z)), (conv_state, h)


# ----------------------------------------------------------------------------- Mamba-2


class RMSNormGated(nnx.Module):
    """Gated grouped RMSNorm of mamba_ssm / HF Mamba2 with ``norm_before_gate=False``.

    ``y = rmsnorm_per_group(x * SiLU(z)) * weight``; computed in float32 at least.
    """

    def __init__(self, features: int, *, group_size: int | None = None, eps: float = 1e-5):
        self.group_size = group_size or features
        if features % self.group_size:
            raise ValueError(f"group_size {self.group_size} must divide {features}")
        self.eps = eps
        self.weight = nnx.Param(jnp.ones((features,), jnp.float32))

    def __call__(self, x: Array, z: Array) -> Array:
        """x, z: (..., features) -> (..., features) in x's dtype."""
        cdt = jnp.result_type(x.dtype, jnp.float32)
        h = x.astype(cdt) * jax.nn.silu(z.astype(cdt))
        g = h.reshape(*h.shape[:-1], -1, self.group_size)
        g = g * jax.lax.rsqrt(jnp.mean(g * g, axis=-1, keepdims=True) + self.eps)
        return (g.reshape(h.shape) * self.weight[...]).astype(x.dtype)


class Mamba2(nnx.Module):
    """Mamba-2 mixer (``mamba_ssm.modules.mamba2.Mamba2`` as copied by MambaPlace; HF ``Mamba2Mixer``).

    ``in_proj(u) -> [z (ED), xBC (ED + 2GN), dt (H)]``; ``xBC -> causal depthwise conv -> SiLU ->
    [x, B, C]``; ``dt = softplus(dt + dt_bias)``; ``y = selective_scan_ssd(x, dt, -exp(A_log), B, C,
    D)`` (one decay per head); ``y = norm(y, z)`` (gate before norm); ``out = out_proj(y)``.

    With ED = expand * d_model, H = ED / headdim, G = ngroups, N = d_state, K = d_conv, the
    parameters are ``in_proj.kernel`` (d_model, 2 ED + 2GN + H), ``conv1d.kernel`` (K, 1, ED + 2GN),
    ``conv1d.bias``, ``dt_bias`` (H,), ``A_log`` (H,), ``D`` (H,), ``norm.weight`` (ED,),
    ``out_proj.kernel`` (ED, d_model). Defaults are the released MambaPlace ones.
    """


    def __init__(
        self,
        d_model: int,
        *,
        d_state: int = 128,
        d_conv: int = 4,
        expand: int = 4,
        headdim: int = 64,
        ngroups: int = 1,
        A_init_range: tuple[float, float] = (1.0, 16.0),
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        norm_eps: float = 1e-5,
        scan_mode: str | None = None,
        rngs: nnx.Rngs,
    ):
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = expand * d_model
        if self.d_inner % headdim:
            raise ValueError(f"d_inner={self.d_inner} is not a multiple of headdim={headdim}")
        self.headdim, self.nheads, self.ngroups = headdim, self.d_inner // headdim, ngroups
        if self.nheads % ngroups:
            raise ValueError(f"ngroups={ngroups} must divide nheads={self.nheads}")
        self.scan_mode = scan_mode
        ed, h = self.d_inner, self.nheads
        self.conv_dim = ed + 2 * ngroups * d_state

        self.in_proj = nnx.Linear(
            d_model, ed + self.conv_dim + h, use_bias=False, kernel_init=_torch_default_kernel, rngs=rngs
        )
        self.conv1d = _causal_depthwise_conv(self.conv_dim, d_conv, rngs)
        self.dt_bias = nnx.Param(_dt_bias_init(dt_min, dt_max, dt_init_floor)(rngs.params(), (h,)))
        lo, hi = A_init_range
        self.A_log = nnx.Param(jnp.log(jax.random.uniform(rngs.params(), (h,), jnp.float32, lo, hi)))
        self.D = nnx.Param(jnp.ones((h,), jnp.float32))
        self.norm = RMSNormGated(ed, group_size=ed // ngroups, eps=norm_eps)
        self.out_proj = nnx.Linear(ed, d_model, use_bias=False, kernel_init=_torch_default_kernel, rngs=rngs)

    def _split_xbc(self, xbc: Array) -> tuple[Array, Array, Array]:
        # (..., ED + 2GN) -> x (..., H, P), B, C (..., G, N)
        gn = self.ngroups * self.d_state
        x, B, C = jnp.split(xbc, [self.d_inner, self.d_inner + gn], axis=-1)
        lead = xbc.shape[:-1]
        return (
            x.reshape(*lead, self.nheads, self.headdim),
            B.reshape(*lead, self.ngroups, self.d_state),
            C.reshape(*lead, self.ngroups, self.d_state),
        )

    def _dt(self, dt: Array) -> Array:
        cdt = jnp.result_type(dt.dtype, jnp.float32)
        return jax.nn.softplus(dt.astype(cdt) + self.dt_bias[...].astype(cdt))

    def __call__(
        self,
        x: Array,
        *,
        mask: Array | None = None,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> Array:
        """Mix a sequence.

        Args:
          x: (B, L, d_model).
          mask: optional (B, L) bool, as in :meth:`Mamba.__call__`.
          train, rng: accepted for the project's call convention; the mixer has no dropout.

        Returns:
          (B, L, d_model).
        """
        del train, rng
        x = _masked(x, mask)
        z, xbc, dt = jnp.split(self.in_proj(x), [self.d_inner, self.d_inner + self.conv_dim], axis=-1)
        xbc = _masked(jax.nn.silu(_causal_conv(self.conv1d, xbc)), mask)
        xs, B, C = self._split_xbc(xbc)
        A = -jnp.exp(self.A_log[...])
        y = selective_scan_ssd(xs, self._dt(dt), A, B, C, self.D[...], mode=self.scan_mode,
                               mask=mask, lengths=_lengths(mask))
        y = self.norm(y.reshape(*y.shape[:-2], self.d_inner), z)
        return _masked(self.out_proj(y), mask)

    def init_cache(self, batch: int, dtype=jnp.float32) -> tuple[Array, Array]:
        """Zero cache: ``(conv_state (B, K-1, ED + 2GN), ssm_state (B, H, P, N))``."""
        return (
            jnp.zeros((batch, self.d_conv - 1, self.conv_dim), dtype),
            jnp.zeros(
                (batch, self.nheads, self.headdim, self.d_state), jnp.result_type(dtype, jnp.float32)
            ),
        )

    def step(self, x_t: Array, cache: tuple[Array, Array]) -> tuple[Array, tuple[Array, Array]]:
        """One token of the recurrent form.

        Args:
          x_t: (B, d_model).
          cache: ``(conv_state, ssm_state)`` as from :meth:`init_cache`.

        Returns:
          ``(y_t (B, d_model), new cache)``.
        """
        conv_state, h = cache
        z, xbc, dt = jnp.split(self.in_proj(x_t), [self.d_inner, self.d_inner + self.conv_dim], axis=-1)
        xbc, conv_state = _conv_step(self.conv1d, conv_state, xbc)
        xs, B, C = self._split_xbc(jax.nn.silu(xbc))
        A = -jnp.exp(self.A_log[...])
        y, h = selective_scan_ssd_step(h, xs, self._dt(dt), A, B, C, self.D[...])
        y = self.norm(y.reshape(*y.shape[:-2], self.d_inner), z)
        return self.out_proj(y), (conv_state, h)
