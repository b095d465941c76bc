"""Checkpoints: Orbax ``CheckpointManager`` behind one small class.

A checkpoint holds two items: ``state`` (the train-state pytree of arrays: params, batch stats,
optimizer state, step, rng) and ``meta`` (JSON: the data-iterator state, the model family, the
config). Orbax writes each step under a temporary name and commits it by rename, so a run killed
mid-save leaves only complete steps behind. The latest ``keep`` steps are kept, plus the best one
by the validation metric.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Optional

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies


class _NoMetricsNote(logging.Filter):
    """Between evaluations steps are saved without metrics on purpose; Orbax warns each time."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "did not provide metrics" not in record.getMessage()


logging.getLogger("absl").addFilter(_NoMetricsNote())


class Checkpointer:
    """Save / restore train states under ``directory`` (made absolute: Orbax needs that).

    Args:
      directory: checkpoint root (``<workdir>/checkpoints``).
      keep: how many of the latest steps to keep.
      best_metric: name of the metric that ranks checkpoints (e.g. ``"val_r5"``), or None.
      best_mode: ``"max"`` or ``"min"``.
    """

    def __init__(self, directory: str, *, keep: int = 2, best_metric: Optional[str] = None,
                 best_mode: str = "max"):
        if best_mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {best_mode!r}")
        self.directory = os.path.abspath(directory)
        self.best_metric, self.best_mode = best_metric, best_mode
        keep_policies = [policies.LatestN(n=keep)]
        if best_metric is not None:
            keep_policies.append(policies.BestN(
                get_metric_fn=lambda m: m[best_metric], reverse=best_mode == "min", n=1,
                keep_checkpoints_without_metrics=False))
        # best_fn only makes Orbax record the metrics; what is kept is the preservation policy.
        options = ocp.CheckpointManagerOptions(
            create=True, enable_async_checkpointing=False,
            best_fn=(lambda m: m[best_metric]) if best_metric else None,
            best_mode=best_mode,
            preservation_policy=policies.AnyPreservationPolicy(keep_policies))
        self._manager = ocp.CheckpointManager(self.directory, item_names=("state", "meta"),
                                              options=options)

    def save(self, step: int, state: Any, meta: dict, metrics: Optional[dict] = None) -> None:
        """Write ``state`` and ``meta`` as ``step``; ``metrics`` ranks it for the best checkpoint."""
        if metrics is not None and self.best_metric is not None and self.best_metric not in metrics:
            metrics = None
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            metrics=metrics, force=True)
        self._manager.wait_until_finished()

    def steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def latest_step(self) -> Optional[int]:
        return self._manager.latest_step()

    def best_step(self) -> Optional[int]:
        """The kept step with the best metric (the latest one when nothing has a metric)."""
        scored = [(m[self.best_metric], s) for s in self.steps()
                  if self.best_metric and (m := self._manager.metrics(s)) is not None
                  and self.best_metric in m]
        if not scored:
            return self.latest_step()
        pick = max if self.best_mode == "max" else min
        return pick(scored)[1]

    def restore_meta(self, step: int) -> dict:
        return dict(self._manager.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"])

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict]:
        """Restore ``step`` into the structure, shapes and dtypes of ``abstract_state``."""
        target = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, abstract_state)
        out = self._manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()))
        return out["state"], dict(out["meta"])

    def close(self) -> None:
        self._manager.close()
