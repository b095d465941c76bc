"""Selective state-space scans (Mamba-1 and the Mamba-2 / SSD scalar-decay variant).

Both scans compute the linear recurrence, with the Euler discretization that every reference
implementation uses (mamba_ssm ``selective_scan_ref``, mambapy, HF ``Mamba2Mixer``)::

    a_t = exp(delta_t * A)            # decay, in (0, 1] because A < 0 and delta > 0
    b_t = delta_t * B_t * x_t         # input
    h_t = a_t * h_{t-1} + b_t         # h_0 = 0
    y_t = <C_t, h_t> + D * x_t

Two interchangeable evaluation modes:

* ``"associative"``: ``jax.lax.associative_scan`` over ``(a, b)`` pairs along the time axis
  (log-depth; materialises the (B, L, D, N) decay and input tensors).
* ``"sequential"``: ``jax.lax.scan`` whose step computes the discretization itself, so the
  forward never builds (B, L, D, N) inputs.

The scan runs in float32 at least (float64 when an input is float64) whatever the input dtype; the
output has ``x``'s dtype. Masked steps leave the state unchanged: ``delta`` is set to 0 there
before ``exp`` (decay 1, input 0), so no ``inf * 0`` can appear in the forward or the gradients.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

Array = jax.Array

SCAN_MODES = ("associative", "sequential")


def default_scan_mode(backend: str | None = None) -> str:
    """The scan mode used when ``mode=None``: ``"sequential"`` on CPU, ``"associative"`` elsewhere.

    Measured with ``benchmarks/scan_vs_attention.py`` (2-core CPU shared with other jobs, load
    average 7-9, jax 0.10.2, fp32, B=8, D=256, N=16, L=8..2048; BENCHMARKS.md): ``lax.scan``
    was faster than ``associative_scan`` in forward+backward at every L but L=8 (a tie; 2.2-4.4x
    from L=16 on), in forward at every L but L=16 (3-35x from L=32 on), compiled 1.9-7.4x faster
    (fwd+bwd) and needed 3-4x less memory (XLA fwd+bwd buffers 870 vs 3339 MiB at L=2048). No
    accelerator was available for this measurement; there the log-depth scan is the published
    winner (jax-anchors.md section 4.6), so accelerators default to "associative".

    Args:
      backend: a JAX backend name; defaults to ``jax.default_backend()``.
    """
    backend = backend or jax.default_backend()
    return "sequential" if backend == "cpu" else "associative"


def _compute_dtype(*arrays: Array) -> jnp.dtype:
    # float32 at least; float64 only when an input is float64 (and x64 is enabled).
    return jnp.result_type(jnp.float32, *(a.dtype for a in arrays))


def _combine(left: tuple[Array, Array], right: tuple[Array, Array]) -> tuple[Array, Array]:
    """Compose two affine maps h -> a*h + b, earlier one on the left (S5 / axlearn operator)."""
    a_l, b_l = left
    a_r, b_r = right
    return a_r * a_l, a_r * b_l + b_r


def _linear_scan(
    discretize: Callable[..., tuple[Array, Array]],
    readout: Callable[..., Array],
    state_shape: tuple[int, ...],
    inputs: tuple[Array, ...],
    *,
    mode: str,
    reverse: bool,
    checkpoint: bool,
) -> Array:
    """Run ``h_t = a_t h_{t-1} + b_t`` and read each state out, in either mode.

    Args:
      discretize: ``(*inputs_t) -> (a_t, b_t)``; written with leading ``...`` so it works on
        whole sequences (B, L, ...) and on single steps (B, ...).
      readout: ``(h_t, *inputs_t) -> y_t``, same broadcasting rule.
      state_shape: shape of one state h_t, (B, ...).
      inputs: per-time-step arrays, each (B, L, ...), already in the compute dtype.
      mode: "associative" or "sequential".
      reverse: scan right to left (h_t depends on t..L-1).
      checkpoint: recompute the discretization in the backward pass instead of storing it.

    Returns:
      The readouts, (B, L, ...).
    """
    if mode == "associative":

        def core(*xs):
            a, b = discretize(*xs)
            _, h = jax.lax.associative_scan(_combine, (a, b), axis=1, reverse=reverse)
            return readout(h, *xs)

        # The whole discretize+scan+contract is recomputed in backward, so no (B, L, D, N)
        # residual is stored (axlearn's policy).
        return (jax.checkpoint(core) if checkpoint else core)(*inputs)

    if mode == "sequential":

        def step(h, xs_t):
            a, b = discretize(*xs_t)
            h = a * h + b
            return h, readout(h, *xs_t)

        # Checkpointing the step keeps only the per-step carry h for backward, not the
        # step's (B, D, N) intermediates.
        # (prevent_cse=False is the documented setting inside scan.)
        step = jax.checkpoint(step, prevent_cse=False) if checkpoint else step
        h0 = jnp.zeros(state_shape, inputs[0].dtype)
        time_major = tuple(jnp.moveaxis(v, 1, 0) for v in inputs)
        _, ys = jax.lax.scan(step, h0, time_major, reverse=reverse)
        return jnp.moveaxis(ys, 0, 1)

    raise ValueError(f"unknown scan mode {mode!r}; expected one of {SCAN_MODES}")


# ----------------------------------------------------------------------------- Mamba-1


def _s6_discretize(x, delta, B, A):
    # x, delta (..., D); B (..., N); A (D, N) -> a, b (..., D, N)
    a = jnp.exp(delta[..., None] * A)
    b = (delta * x)[..., None] * B[..., None, :]
    return a, b


def _s6_readout(h, x, delta, B, C):
    del x, delta, B
    return jnp.einsum("...dn,...n->...d", h, C)


def selective_scan(
    x: Array,
    delta: Array,
    A: Array,
    B: Array,
    C: Array,
    D: Array,
    *,
    mode: str | None = None,
    reverse: bool = False,
    checkpoint: bool = False,
    mask: Array | None = None,
) -> Array:
    """Mamba-1 selective scan (S6), one decay per channel and state.

    Args:
      x: inputs, (B, L, D).
      delta: positive step sizes (already softplus'ed, bias included), (B, L, D).
      A: negative continuous-time state matrix diagonal, (D, N) (``-exp(A_log)``).
      B: input projections, (B, L, N).
      C: output projections, (B, L, N).
      D: skip connection, (D,).
      mode: "associative" | "sequential" | None (``default_scan_mode()``).
      reverse: run right to left.
      checkpoint: rematerialise the discretized (B, L, D, N) tensors in backward.
      mask: optional (B, L) bool; False steps leave the state unchanged (their outputs still
        read the carried state: y_t = <C_t, h_{t-1}> + D x_t).

    Returns:
      y, (B, L, D), in ``x.dtype``.
    """
    mode = mode or default_scan_mode()
    cdt = _compute_dtype(x, delta, A, B, C, D)
    x_, delta, A, B, C, D = (v.astype(cdt) for v in (x, delta, A, B, C, D))
    if mask is not None:
        delta = jnp.where(mask[..., None], delta, 0.0)  # before exp: decay 1, input 0
    batch, _, d = x_.shape
    y = _linear_scan(
        lambda x_t, dt_t, b_t, c_t: _s6_discretize(x_t, dt_t, b_t, A),
        _s6_readout,
        (batch, d, A.shape[-1]),
        (x_, delta, B, C),
        mode=mode,
        reverse=reverse,
        checkpoint=checkpoint,
    )
    return (y + D * x_).astype(x.dtype)


def selective_scan_step(
    h: Array, x: Array, delta: Array, A: Array, B: Array, C: Array, D: Array
) -> tuple[Array, Array]:
    """One recurrent step of :func:`selective_scan` (for token-by-token inference).

    Args:
      h: state, (B, D, N).
      x, delta: (B, D).
      A: (D, N).
      B, C: (B, N).
      D: (D,).

    Returns:
      ``(y, h)``: output (B, D) in ``x.dtype`` and the new state (B, D, N) in the compute dtype.
    """
    cdt = _compute_dtype(h, x, delta, A, B, C, D)
    x_, delta, A, B, C, D, h = (v.astype(cdt) for v in (x, delta, A, B, C, D, h))
    a, b = _s6_discretize(x_, delta, B, A)
    h = a * h + b
    y = _s6_readout(h, x_, delta, B, C) + D * x_
    return y.astype(x.dtype), h


# ----------------------------------------------------------------------------- Mamba-2 (SSD)


def _repeat_groups(v: Array, nheads: int) -> Array:
    # (..., G, N) -> (..., H, N): head h reads group h // (H // G), as torch repeat_interleave.
    groups = v.shape[-2]
    if nheads % groups:
        raise ValueError(f"ngroups={groups} must divide nheads={nheads}")
    return jnp.repeat(v, nheads // groups, axis=-2)


def _ssd_discretize(x, dt, B, A):
    # x (..., H, P); dt (..., H); B (..., H, N); A (H,) -> a (..., H, 1, 1), b (..., H, P, N)
    a = jnp.exp(dt * A)[..., None, None]
    b = (dt[..., None] * x)[..., None] * B[..., None, :]
    return a, b


def _ssd_readout(h, x, dt, B, C):
    del x, dt, B
    return jnp.einsum("...hpn,...hn->...hp", h, C)


def selective_scan_ssd(
    x: Array,
    dt: Array,
    A: Array,
    B: Array,
    C: Array,
    D: Array,
    *,
    mode: str | None = None,
    reverse: bool = False,
    checkpoint: bool = False,
    mask: Array | None = None,
) -> Array:
    """Mamba-2 scan: one scalar decay per head, state (P, N) per head, B/C shared per group.

    Evaluated as a plain linear recurrence (not the chunked SSD matmul form), which is exact and
    the cheaper choice at MambaPlace lengths (L <= ~128). In associative mode the decay leaf is
    (B, L, H, 1, 1) next to the (B, L, H, P, N) input leaf.

    Args:
      x: inputs, (B, L, H, P).
      dt: positive step sizes (softplus'ed, dt_bias included), (B, L, H).
      A: negative decay rate per head, (H,).
      B, C: (B, L, G, N); G (ngroups) divides H.
      D: skip connection per head, (H,).
      mode, reverse, checkpoint, mask: as in :func:`selective_scan`.

    Returns:
      y, (B, L, H, P), in ``x.dtype``.
    """
    mode = mode or default_scan_mode()
    cdt = _compute_dtype(x, dt, A, B, C, D)
    x_, dt, A, B, C, D = (v.astype(cdt) for v in (x, dt, A, B, C, D))
    batch, _, nheads, headdim = x_.shape
    B, C = _repeat_groups(B, nheads), _repeat_groups(C, nheads)
    if mask is not None:
        dt = jnp.where(mask[..., None], dt, 0.0)
    y = _linear_scan(
        lambda x_t, dt_t, b_t, c_t: _ssd_discretize(x_t, dt_t, b_t, A),
        _ssd_readout,
        (batch, nheads, headdim, B.shape[-1]),
        (x_, dt, B, C),
        mode=mode,
        reverse=reverse,
        checkpoint=checkpoint,
    )
    return (y + D[:, None] * x_).astype(x.dtype)


def selective_scan_ssd_step(
    h: Array, x: Array, dt: Array, A: Array, B: Array, C: Array, D: Array
) -> tuple[Array, Array]:
    """One recurrent step of :func:`selective_scan_ssd`.

    Args:
      h: state, (B, H, P, N).
      x: (B, H, P).
      dt: (B, H).
      A, D: (H,).
      B, C: (B, G, N).

    Returns:
      ``(y, h)``: output (B, H, P) in ``x.dtype`` and the new state in the compute dtype.
    """
    cdt = _compute_dtype(h, x, dt, A, B, C, D)
    x_, dt, A, B, C, D, h = (v.astype(cdt) for v in (x, dt, A, B, C, D, h))
    B, C = _repeat_groups(B, x_.shape[-2]), _repeat_groups(C, x_.shape[-2])
    a, b = _ssd_discretize(x_, dt, B, A)
    h = a * h + b
    y = _ssd_readout(h, x_, dt, B, C) + D[:, None] * x_
    return y.astype(x.dtype), h
