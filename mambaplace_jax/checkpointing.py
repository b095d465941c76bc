"""Checkpoints: Orbax ``CheckpointManager`` behind one small class, verified on restore.

A checkpoint step holds three items, so what only evaluates restores only what it needs:

* ``model``: ``{"params", "rest"}`` (``nnx.Param`` and the other variables, e.g. BatchNorm
  statistics) — all that evaluation, localization and conversion read;
* ``train``: ``{"step", "opt_state"}`` — what a resumed run adds (absent in converted weights);
* ``meta``: JSON (the data-iterator state, the model family, the config; ``workdir.meta``).

Steps written before the split hold one ``state`` item (the whole train state); they restore
through the same calls (``model`` / ``train`` read out of it), so older work dirs still load.

Orbax writes each step under a temporary name and commits it by rename, so a run killed mid-save
leaves only complete steps behind. The latest ``keep`` steps are kept, plus the best one by the
validation metric.

Verification: after a save, ``checksums.json`` in the step folder records the size and sha256 of
every file of the step (written under a temporary name and renamed, as the dataset manifest). A
restore re-hashes the files first and refuses a step whose files changed, went missing or whose
arrays are not finite (``CheckpointError``); ``restore_first_good`` then falls back to the next
candidate step and says so. A state with non-finite values is never written
(``NonFiniteStateError``). Steps saved before checksums existed are restored unverified.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

from mambaplace_jax.errors import CheckpointError
from mambaplace_jax.files import sha256_file
from mambaplace_jax.parallel import barrier, fetch, is_primary

CHECKSUMS = "checksums.json"
LEGACY_ITEM = "state"  # the one train-state item of steps written before the split


class NonFiniteStateError(ValueError):
    """A state with NaN / Inf values was about to be saved."""


class _NoMetricsNote(logging.Filter):
    """Between evaluations steps are saved without metrics on purpose; Orbax warns each time."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "did not provide metrics" not in record.getMessage()


logging.getLogger("absl").addFilter(_NoMetricsNote())


def _all_finite(tree: Any) -> bool:
    # This process's copy of each array: replicated states hold the same values everywhere.
    leaves = [x for x in jax.tree.leaves(fetch(tree))
              if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.inexact)]
    return all(bool(np.all(np.isfinite(x))) for x in leaves)


def _shape_dtype(x) -> jax.ShapeDtypeStruct:
    """A restore target leaf; one without a placement (``jax.eval_shape``) goes to device 0."""
    sharding = getattr(x, "sharding", None) or jax.sharding.SingleDeviceSharding(
        jax.local_devices()[0])
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)


def _check_fit(where: str, saved: Any, target: Any) -> None:
    """Raise ``ValueError`` naming the first array of ``target`` (a tree of ShapeDtypeStructs)
    that ``saved`` (Orbax's metadata of the item) lacks, has with another shape, or has extra.
    Checked before reading, so that a misfit is one clear line rather than an error partway
    through Orbax's reads (which left their pending reads behind)."""
    have = ocp.tree.to_flat_dict(saved)
    want = ocp.tree.to_flat_dict(ocp.tree.serialize_tree(target))
    name = lambda key: ".".join(str(k) for k in key if k != "value")  # noqa: E731 - NNX's leaf
    missing, extra = (sorted(a.keys() - b.keys(), key=str) for a, b in ((want, have), (have, want)))
    if missing:
        raise ValueError(f"{where} has no {name(missing[0])} (the model has {len(want)} arrays, "
                         f"the checkpoint {len(have)})")
    if extra:
        raise ValueError(f"{where} holds {name(extra[0])}, which the model does not have")
    for key in sorted(want, key=str):
        if tuple(have[key].shape) != tuple(want[key].shape):
            raise ValueError(f"{where}: {name(key)} is {tuple(have[key].shape)} in the "
                             f"checkpoint, {tuple(want[key].shape)} in the model")


def _file_digests(root: Path) -> dict[str, list]:
    return {p.relative_to(root).as_posix(): [p.stat().st_size, sha256_file(p)]
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != CHECKSUMS}


class Checkpointer:
    """Save / restore train states under ``directory`` (made absolute: Orbax needs that).

    Args:
      directory: checkpoint root (``<workdir>/checkpoints/<stage>``).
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
        self._manager = ocp.CheckpointManager(
            self.directory, item_names=("model", "train", "meta", LEGACY_ITEM), options=options)
        self._verified: set[int] = set()  # steps already hashed by this instance

    def step_dir(self, step: int) -> Path:
        return Path(self.directory) / str(step)

    def save(self, step: int, model: Any, meta: dict, *, train: Any = None,
             metrics: Optional[dict] = None) -> None:
        """Write ``model`` (and ``train`` when given) and ``meta`` as ``step``; ``metrics`` ranks
        it for the best checkpoint.

        Raises:
          NonFiniteStateError: ``model`` or ``train`` holds NaN / Inf (nothing is written).
        """
        if not _all_finite((model, train)):
            raise NonFiniteStateError(f"the state of step {step} holds non-finite values; "
                                      "not saved")
        if metrics is not None and self.best_metric is not None and self.best_metric not in metrics:
            metrics = None
        items = {"model": ocp.args.StandardSave(model), "meta": ocp.args.JsonSave(meta)}
        if train is not None:
            items["train"] = ocp.args.StandardSave(train)
        self._manager.save(step, args=ocp.args.Composite(**items), metrics=metrics, force=True)
        self._manager.wait_until_finished()
        barrier(f"checkpoint-{step}-written")  # every process's files are in place
        if is_primary():
            d = self.step_dir(step)
            tmp = d / (CHECKSUMS + ".tmp")
            tmp.write_text(json.dumps({"version": 1, "files": _file_digests(d)}, sort_keys=True))
            os.replace(tmp, d / CHECKSUMS)
        barrier(f"checkpoint-{step}-hashed")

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

    def candidates(self, prefer: str) -> list[int]:
        """Steps to try, best first: ``prefer`` "latest" (resume) or "best" (evaluate), then the
        other steps newest first."""
        first = self.latest_step() if prefer == "latest" else self.best_step()
        rest = sorted((s for s in self.steps() if s != first), reverse=True)
        return ([first] if first is not None else []) + rest

    def verify(self, step: int) -> None:
        """Raise ``CheckpointError`` when the files of ``step`` differ from its checksums.

        Hashed once per instance: ``restore_meta`` then ``restore`` of one step read it once."""
        if step in self._verified:
            return
        d = self.step_dir(step)
        path = d / CHECKSUMS
        if not path.exists():
            return  # saved before checksums existed (or killed between commit and checksums)
        try:
            want = json.loads(path.read_text())["files"]
        except (ValueError, KeyError, TypeError, OSError):
            raise CheckpointError(f"{path} is unreadable") from None
        got = _file_digests(d)
        for name, (size, digest) in sorted(want.items()):
            if name not in got:
                raise CheckpointError(f"{d / name} is missing")
            if got[name] != [size, digest]:
                how = (f"{got[name][0]} bytes, {size} when saved" if got[name][0] != size
                       else "same size, other sha256")
                raise CheckpointError(f"{d / name} has changed since it was saved ({how})")
        self._verified.add(step)

    def restore_meta(self, step: int) -> dict:
        self.verify(step)
        try:
            return dict(self._manager.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))["meta"])
        except Exception as e:  # noqa: BLE001 - Orbax raises many types for a damaged step
            raise CheckpointError(f"{self.step_dir(step)}: unreadable meta "
                                  f"({type(e).__name__})") from None

    def has_train_state(self, step: int) -> bool:
        """Whether ``step`` can resume training (converted weights hold no optimizer state)."""
        d = self.step_dir(step)
        return (d / "train").is_dir() or (d / LEGACY_ITEM).is_dir()

    def restore(self, step: int, model: Any, train: Any = None) -> tuple[Any, Any, dict]:
        """Restore ``step`` into the structure, shapes and dtypes of ``model`` (and ``train``).

        Returns ``(model, train, meta)``; ``train`` is None when not asked for or when the step
        has none (``has_train_state``).

        Raises:
          CheckpointError: the step's files changed, or its arrays are not finite.
          ValueError and Orbax's errors: the step does not fit the targets.
        """
        self.verify(step)
        want_train = train is not None and self.has_train_state(step)
        if (self.step_dir(step) / LEGACY_ITEM).is_dir():
            target = {**model, **(train if want_train else {})}
            target = jax.tree_util.tree_map(_shape_dtype, target)
            out = self._manager.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore(), **{LEGACY_ITEM: ocp.args.PyTreeRestore(
                    target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
                    partial_restore=True)}))
            old = out[LEGACY_ITEM]
            got_model = {k: old[k] for k in model}
            got_train = {k: old[k] for k in train} if want_train else None
        else:
            targets = {"model": jax.tree_util.tree_map(_shape_dtype, model)}
            if want_train:
                targets["train"] = jax.tree_util.tree_map(_shape_dtype, train)
            for item, target in targets.items():
                where = self.step_dir(step) / item
                _check_fit(str(where), ocp.StandardCheckpointHandler().metadata(where).tree, target)
            items = {k: ocp.args.StandardRestore(v) for k, v in targets.items()}
            items["meta"] = ocp.args.JsonRestore()
            out = self._manager.restore(step, args=ocp.args.Composite(**items))
            got_model, got_train = out["model"], out["train"] if want_train else None
        if not _all_finite((got_model, got_train)):
            raise CheckpointError(f"{self.step_dir(step)} holds non-finite arrays")
        return got_model, got_train, dict(out["meta"])

    def restore_first_good(self, steps: Iterable[int], restore: Callable[[int], Any], *,
                           log: Callable[[str], None] = print, quarantine: bool = False) -> Any:
        """``restore(step)`` for the first of ``steps`` that is not a ``CheckpointError``.

        Each unusable step is reported in one line; with ``quarantine`` (a resumed run, which
        will save those step numbers again) it is moved to ``<directory>.corrupt/``, not deleted.

        Raises:
          CheckpointError: no step could be restored.
        """
        reasons = []
        for step in steps:
            try:
                return restore(step)
            except CheckpointError as e:
                reasons.append(f"step {step}: {e}")
                log(f"warning: checkpoint step {step} is unusable ({e}); trying an older one")
                if quarantine:
                    self.quarantine(step)
        raise CheckpointError(f"no usable checkpoint in {self.directory} ("
                              + ("; ".join(reasons) or "no steps") + ")")

    def quarantine(self, step: int) -> Path:
        dest = Path(self.directory + ".corrupt") / str(step)
        if is_primary():  # the processes of a run share the directory
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists():
                shutil.rmtree(dest)
            shutil.move(str(self.step_dir(step)), str(dest))
        barrier(f"quarantine-{step}")
        self._manager.reload()
        return dest

    def close(self) -> None:
        self._manager.close()
