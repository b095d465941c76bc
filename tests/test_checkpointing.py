import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from mambaplace_jax.checkpointing import Checkpointer


def test_keeps_latest_and_best_and_restores_exactly(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"), keep=2, best_metric="r5")
    model = {"params": {"w": jnp.arange(12.0).reshape(3, 4)}, "rest": {"m": jnp.ones(2)}}
    for step, r5 in [(1, 0.5), (2, 0.9), (3, 0.2), (4, 0.3), (5, 0.1)]:
        ck.save(step, model, {"iterator": {"epoch": step}}, train={"step": jnp.array(step)},
                metrics={"r5": r5})
    assert ck.steps() == [2, 4, 5] and ck.best_step() == 2 and ck.latest_step() == 5
    again = Checkpointer(str(tmp_path / "ck"), keep=2, best_metric="r5")
    restored, train, meta = again.restore(2, model, {"step": jnp.array(0)})
    assert meta == {"iterator": {"epoch": 2}} and int(train["step"]) == 2
    np.testing.assert_array_equal(restored["params"]["w"], model["params"]["w"])
    # Evaluation restores the model item alone.
    restored, train, _ = again.restore(2, model)
    assert train is None and again.has_train_state(2)
    np.testing.assert_array_equal(restored["rest"]["m"], 1.0)


def test_a_step_without_train_state_restores_for_evaluation(tmp_path):
    """Converted weights are saved without an optimizer state."""
    ck = Checkpointer(str(tmp_path / "ck"))
    model = {"params": {"w": jnp.arange(3.0)}, "rest": {}}
    ck.save(0, model, {"converted": True})
    assert not ck.has_train_state(0)
    restored, train, meta = ck.restore(0, model, {"step": jnp.array(0)})
    assert train is None and meta == {"converted": True}
    np.testing.assert_array_equal(restored["params"]["w"], [0.0, 1.0, 2.0])


def test_steps_written_before_the_item_split_still_restore(tmp_path):
    """Older work dirs hold one ``state`` item (the whole train state)."""
    old = {"step": jnp.array(7), "params": {"w": jnp.arange(4.0)}, "rest": {"m": jnp.ones(2)},
           "opt_state": {"mu": jnp.full((4,), 0.5)}}
    manager = ocp.CheckpointManager(
        str(tmp_path / "ck"), item_names=("state", "meta"),
        options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False))
    manager.save(7, args=ocp.args.Composite(state=ocp.args.StandardSave(old),
                                            meta=ocp.args.JsonSave({"stage": "coarse"})))
    manager.wait_until_finished()
    manager.close()
    ck = Checkpointer(str(tmp_path / "ck"))
    assert ck.has_train_state(7)
    target_model = {"params": {"w": jnp.zeros(4)}, "rest": {"m": jnp.zeros(2)}}
    model, train, meta = ck.restore(7, target_model)
    assert train is None and meta == {"stage": "coarse"}
    np.testing.assert_array_equal(model["params"]["w"], [0.0, 1.0, 2.0, 3.0])
    model, train, _ = ck.restore(7, target_model, {"step": jnp.array(0),
                                                   "opt_state": {"mu": jnp.zeros(4)}})
    assert int(train["step"]) == 7
    np.testing.assert_array_equal(train["opt_state"]["mu"], 0.5)
    np.testing.assert_array_equal(model["rest"]["m"], 1.0)


def test_min_mode_for_errors(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"), keep=1, best_metric="err", best_mode="min")
    for step, err in [(1, 0.3), (2, 0.1), (3, 0.2)]:
        ck.save(step, {"x": jnp.zeros(2)}, {}, metrics={"err": err})
    assert ck.steps() == [2, 3] and ck.best_step() == 2


def test_a_misfit_names_the_array_and_its_shapes(tmp_path):
    """A target that lacks, adds or reshapes an array: one ValueError naming it (and the shapes)."""
    ck = Checkpointer(str(tmp_path / "ck"))
    ck.save(1, {"params": {"w": jnp.zeros((3, 4)), "b": jnp.zeros(4)}}, {})
    where = str(tmp_path / "ck" / "1" / "model")
    cases = [({"w": jnp.zeros((3, 5)), "b": jnp.zeros(4)}, "params.w is (3, 4) in the checkpoint, (3, 5) in the model"),
             ({"w": jnp.zeros((3, 4)), "b": jnp.zeros(4), "c": jnp.zeros(1)}, "has no params.c"),
             ({"w": jnp.zeros((3, 4))}, "holds params.b, which the model does not have")]
    for params, says in cases:
        with pytest.raises(ValueError) as e:
            ck.restore(1, {"params": params})
        assert str(e.value).startswith(where) and says in str(e.value), str(e.value)
