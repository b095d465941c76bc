import jax.numpy as jnp
import numpy as np

from mambaplace_jax.train.checkpointing import Checkpointer


def test_keeps_latest_and_best_and_restores_exactly(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"), keep=2, best_metric="r5")
    state = {"params": {"w": jnp.arange(12.0).reshape(3, 4)}, "step": jnp.array(0)}
    for step, r5 in [(1, 0.5), (2, 0.9), (3, 0.2), (4, 0.3), (5, 0.1)]:
        ck.save(step, {**state, "step": jnp.array(step)}, {"iterator": {"epoch": step}}, {"r5": r5})
    assert ck.steps() == [2, 4, 5] and ck.best_step() == 2 and ck.latest_step() == 5
    again = Checkpointer(str(tmp_path / "ck"), keep=2, best_metric="r5")
    restored, meta = again.restore(2, state)
    assert meta == {"iterator": {"epoch": 2}} and int(restored["step"]) == 2
    np.testing.assert_array_equal(restored["params"]["w"], state["params"]["w"])


def test_min_mode_for_errors(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"), keep=1, best_metric="err", best_mode="min")
    for step, err in [(1, 0.3), (2, 0.1), (3, 0.2)]:
        ck.save(step, {"x": jnp.zeros(2)}, {}, {"err": err})
    assert ck.steps() == [2, 3] and ck.best_step() == 2
