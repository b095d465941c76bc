"""Linear + BatchNorm1d + ReLU stacks, matching the PyTorch originals' `get_mlp` / `get_mlp2`.

PyTorch reference (Text2Loc / MambaPlace `models/language_encoder.py`)::

    get_mlp([c0, c1, c2])  = Sequential(Sequential(Linear(c0, c1), BatchNorm1d(c1), ReLU()),
                                        Sequential(Linear(c1, c2), BatchNorm1d(c2), ReLU()))
    get_mlp2([c0, c1, c2]) = same, but the last block has no ReLU.

`MLP(channels, final_relu=True)` is `get_mlp`, `final_relu=False` is `get_mlp2`. Torch state-dict
keys `<name>.<i>.0.weight` (Linear of block i) and `<name>.<i>.1.running_mean` (BatchNorm of block
i) map onto the NNX paths `('layers', i, 'linear', 'kernel')` / `('layers', i, 'bn',
'running_mean')`; the modules declare that mapping with a `torch_params()` hook, which
`mambaplace_jax.convert` reads (see its docs for the hook format).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx


def torch_linear(
    in_features: int,
    out_features: int,
    *,
    rngs: nnx.Rngs,
    use_bias: bool = True,
    param_dtype=jnp.float32,
) -> nnx.Linear:
    """An `nnx.Linear` initialised like `torch.nn.Linear`.

    torch draws weight and bias from U(-1/sqrt(in), 1/sqrt(in)) (kaiming_uniform with a=sqrt(5)).
    Kernel shape (in, out) = torch weight.T.
    """
    bound = 1.0 / math.sqrt(in_features)

    def init(key, shape, dtype=param_dtype):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return nnx.Linear(
        in_features,
        out_features,
        use_bias=use_bias,
        kernel_init=init,
        bias_init=init,
        param_dtype=param_dtype,
        rngs=rngs,
    )


class BatchNorm1d(nnx.Module):
    """`torch.nn.BatchNorm1d` over the last axis, with an optional mask of valid rows.

    Differences from `nnx.BatchNorm`, all to match torch exactly:
      * momentum is torch's (weight of the NEW batch statistic, default 0.1);
      * the running variance is updated with the UNBIASED batch variance (n / (n - 1)), while the
        batch itself is normalised with the biased one, as torch does;
      * the variance is computed two-pass (no E[x^2] - E[x]^2 cancellation).

    Parameters use the torch names: `weight`, `bias` (nnx.Param), `running_mean`, `running_var`
    (nnx.BatchStat); torch's `num_batches_tracked` is not kept (unused with a fixed momentum).

    Masking: in train mode, rows where `mask` is False do not enter the batch statistics (so padding
    objects do not pollute them); they are still normalised with the batch statistics and their
    outputs are finite but meaningless. With fewer than two valid rows, the unbiased correction
    uses n / max(n - 1, 1) (torch raises for a single row); with no valid row at all, the running
    statistics are left unchanged. The mask has no effect in eval mode.
    """

    def __init__(
        self,
        num_features: int,
        *,
        eps: float = 1e-5,
        momentum: float = 0.1,
        param_dtype=jnp.float32,
    ):
        self.num_features = num_features
        self.eps = eps
        self.momentum = momentum
        self.weight = nnx.Param(jnp.ones((num_features,), param_dtype))
        self.bias = nnx.Param(jnp.zeros((num_features,), param_dtype))
        self.running_mean = nnx.BatchStat(jnp.zeros((num_features,), param_dtype))
        self.running_var = nnx.BatchStat(jnp.ones((num_features,), param_dtype))

    def torch_params(self):
        # Attribute names already equal the torch names; only the counter needs declaring.
        return {"num_batches_tracked": None}

    def __call__(
        self, x: jax.Array, *, mask: jax.Array | None = None, train: bool = False
    ) -> jax.Array:
        """Normalise `x`.

        Args:
          x: (..., C) features; all leading axes are pooled for the statistics.
          mask: optional bool (...,) = x.shape[:-1], True for rows that count (train mode only).
          train: use (and record) batch statistics instead of the running ones.

        Returns:
          (..., C), dtype promoted with float32.
        """
        dtype = jnp.result_type(x.dtype, self.weight.get_value().dtype, jnp.float32)
        x = x.astype(dtype)
        if train:
            flat = x.reshape(-1, self.num_features)
            if mask is None:
                w = jnp.ones((flat.shape[0], 1), dtype)
            else:
                w = mask.reshape(-1, 1).astype(dtype)
            n = w.sum()
            mean = (w * flat).sum(0) / jnp.maximum(n, 1.0)
            var = (w * jnp.square(flat - mean)).sum(0) / jnp.maximum(n, 1.0)
            unbiased = var * (n / jnp.maximum(n - 1.0, 1.0))
            m = self.momentum
            old_mean = self.running_mean.get_value()
            old_var = self.running_var.get_value()
            has_rows = n > 0
            self.running_mean.set_value(
                jnp.where(has_rows, (1 - m) * old_mean + m * mean, old_mean).astype(old_mean.dtype)
            )
            self.running_var.set_value(
                jnp.where(has_rows, (1 - m) * old_var + m * unbiased, old_var).astype(old_var.dtype)
            )
        else:
            mean = self.running_mean.get_value().astype(dtype)
            var = self.running_var.get_value().astype(dtype)
        inv = jax.lax.rsqrt(var + self.eps)
        return (x - mean) * inv * self.weight.get_value() + self.bias.get_value()


class MLPBlock(nnx.Module):
    """One `Sequential(Linear, BatchNorm1d[, ReLU])` block; torch keys `0.*` and `1.*`."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        relu: bool,
        batchnorm: bool = True,
        rngs: nnx.Rngs,
    ):
        self.relu = relu
        self.linear = torch_linear(in_features, out_features, rngs=rngs)
        self.bn = BatchNorm1d(out_features) if batchnorm else None

    def torch_params(self):
        table = {"0": (("linear",), None)}
        if self.bn is not None:
            table["1"] = (("bn",), None)
        return table

    def __call__(
        self, x: jax.Array, *, mask: jax.Array | None = None, train: bool = False
    ) -> jax.Array:
        """(..., in) -> (..., out); `mask` (...,) marks rows that enter BatchNorm statistics."""
        y = self.linear(x)
        if self.bn is not None:
            y = self.bn(y, mask=mask, train=train)
        return jax.nn.relu(y) if self.relu else y


class MLP(nnx.Module):
    """`get_mlp` (final_relu=True) or `get_mlp2` (final_relu=False).

    One block per consecutive pair of `channels`: Linear -> BatchNorm1d -> ReLU, the last block
    without ReLU when `final_relu` is False. With `batchnorm=False` the blocks are Linear -> ReLU
    (torch `add_batchnorm=False`).

    NNX layout: `layers[i].linear` (nnx.Linear), `layers[i].bn` (BatchNorm1d). Torch layout:
    `<i>.0.weight/bias`, `<i>.1.weight/bias/running_mean/running_var/num_batches_tracked`.
    """

    def __init__(
        self,
        channels: Sequence[int],
        *,
        final_relu: bool,
        batchnorm: bool = True,
        rngs: nnx.Rngs,
    ):
        if len(channels) < 2:
            raise ValueError(f"MLP needs at least two channel sizes, got {list(channels)}")
        n = len(channels) - 1
        self.layers = nnx.List(
            [
                MLPBlock(
                    channels[i],
                    channels[i + 1],
                    relu=final_relu or i < n - 1,
                    batchnorm=batchnorm,
                    rngs=rngs,
                )
                for i in range(n)
            ]
        )

    def torch_params(self):
        return {str(i): (("layers", i), None) for i in range(len(self.layers))}

    def __call__(
        self, x: jax.Array, *, mask: jax.Array | None = None, train: bool = False
    ) -> jax.Array:
        """Apply all blocks.

        Args:
          x: (..., C_in); leading axes are pooled for BatchNorm statistics (torch sees (N, C)).
          mask: optional bool (...,), True for valid rows; padded rows are left out of the
            BatchNorm batch statistics in train mode (their outputs are computed but meaningless).
          train: BatchNorm uses and updates batch statistics.

        Returns:
          (..., C_out).
        """
        for layer in self.layers:
            x = layer(x, mask=mask, train=train)
        return x
