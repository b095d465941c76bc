"""``nn.pool.max_pool``: masked values, torch's ``max(dim)`` gradient, finite under any compilation."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import XLA_TEST_FLAGS

from mambaplace_jax.nn.pool import max_pool

REPO = Path(__file__).resolve().parents[1]


def test_values_match_the_masked_max_and_empty_rows_are_zero():
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 4))
    mask = jnp.array([[1, 1, 0, 0, 1], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], bool)
    out = max_pool(x, mask, axis=1)
    want = np.where(np.asarray(mask)[..., None], np.asarray(x), -np.inf).max(1)
    want[1] = 0.0
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(max_pool(x, axis=1), np.asarray(x).max(1))
    np.testing.assert_array_equal(max_pool(x, axis=-2), np.asarray(x).max(1))
    with pytest.raises(ValueError, match="feature axis"):
        max_pool(x, axis=-1)


def test_gradient_goes_to_the_first_argmax_only():
    x = jnp.array([[[1.0, 5.0], [3.0, 5.0], [3.0, -1.0]]])  # ties in both features
    g = jax.grad(lambda v: jnp.sum(max_pool(v, axis=1) * jnp.array([2.0, 7.0])))(x)
    np.testing.assert_array_equal(g, [[[0.0, 7.0], [2.0, 0.0], [0.0, 0.0]]])
    mask = jnp.array([[True, False, True]])
    g = jax.grad(lambda v: jnp.sum(max_pool(v, mask, axis=1)))(x)
    np.testing.assert_array_equal(g, [[[0.0, 1.0], [0.0, 0.0], [1.0, 0.0]]])
    g = jax.grad(lambda v: jnp.sum(max_pool(v, jnp.zeros((1, 3), bool), axis=1)))(x)
    np.testing.assert_array_equal(g, np.zeros_like(x))  # nothing valid: no gradient, no NaN


@pytest.mark.torch
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_gradient_equals_torch_max_dim_backward(dtype):
    import torch

    rng = np.random.default_rng(0)
    x = rng.integers(-3, 4, size=(4, 6, 5, 3)).astype(dtype)  # small integers: many ties
    w = rng.normal(size=(4, 6, 3)).astype(dtype)
    for axis in (1, 2):
        wa = w if axis == 2 else rng.normal(size=(4, 5, 3)).astype(dtype)
        tx = torch.tensor(x, requires_grad=True)
        (tx.max(dim=axis).values * torch.tensor(wa)).sum().backward()
        with jax.enable_x64(dtype == np.float64):
            g = jax.grad(lambda v: jnp.sum(max_pool(v, axis=axis) * wa))(jnp.asarray(x))
            assert g.dtype == dtype
            np.testing.assert_array_equal(np.asarray(g), tx.grad.numpy())


def test_training_stays_finite_with_most_optimizations_disabled(tmp_path, tiny_city):
    """The plain jnp.max gradient became non-finite at step 3 of the tiny coarse run under this
    flag; a few jitted train steps of every family and stage must stay finite."""
    code = f"""
import jax, json
jax.config.update("jax_disable_most_optimizations", True)
from mambaplace_jax import config as cfg
from mambaplace_jax.data import store
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax import workdir
from mambaplace_jax.models import split_model
from mambaplace_jax.train import loop, steps
train = SplitData(store.load_dataset({str(tiny_city)!r}), "train")
tok = loop.load_tokenizer(__import__("pathlib").Path({str(tmp_path)!r}), train)
out = {{}}
for family, stage in [("mambaplace", "coarse"), ("text2loc", "coarse"),
                      ("mambaplace_release", "coarse"), ("mambaplace", "fine")]:
    c = cfg.base_config(family, "tiny")
    it = loop.make_iterator(stage, train, c, tok, train=True, batch_size=8, seed=0)
    graphdef, params, rest = split_model(workdir.build_stage_model(c, stage, tok.vocab_size))
    tx = loop.make_tx(stage, getattr(c.train, stage), params, it.batches_per_epoch)
    state = steps.TrainState.create(params, rest, tx)
    step = jax.jit(steps.make_train_step(graphdef, tx, loop.make_stage(stage, c)))
    losses = []
    for _ in range(5):
        state, m = step(state, next(it), jax.random.PRNGKey(0))
        losses.append(float(m["loss"]))
    out[family + "-" + stage] = losses
print(json.dumps(out))
"""
    env = {**os.environ, "PYTHONPATH": str(REPO), "XLA_FLAGS": XLA_TEST_FLAGS}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    losses = json.loads(res.stdout.strip().splitlines()[-1])
    assert len(losses) == 4
    for name, ls in losses.items():
        assert len(ls) == 5 and all(np.isfinite(ls)), (name, ls)
