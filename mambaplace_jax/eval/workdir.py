"""Load a trained work dir (``mambaplace_jax.workdir`` layout) for evaluation and localization.

For each stage present (coarse required, fine optional) the BEST checkpoint (by the stage's
``workdir.BEST_METRIC``) is restored, parameters only (no optimizer is built), into the
abstract model of the config stored in that checkpoint's meta, so a work dir whose ``config.json`` was overwritten by a later stage still
rebuilds each model exactly as it was trained. Every failure a user can fix is a
``errors.UserError`` with one line saying what to do.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, Optional

import ml_collections

from mambaplace_jax import workdir as wd
from mambaplace_jax.data import text
from mambaplace_jax.errors import UserError, one_line
from mambaplace_jax.eval import embed, guards
from mambaplace_jax.parallel import replicate


@dataclasses.dataclass
class StageModel:
    """One restored stage: its config, checkpoint step, and the split model."""

    stage: str
    step: int
    config: ml_collections.ConfigDict
    meta: dict
    graphdef: Any
    params: Any
    rest: Any
    _encoders: dict = dataclasses.field(default_factory=dict, repr=False)

    def encoder(self, mesh) -> embed.Encoder:
        """An ``embed.Encoder`` with the state replicated on ``mesh`` (cached per device set)."""
        key = tuple(d.id for d in mesh.devices.flat)
        if key not in self._encoders:
            params, rest = replicate((self.params, self.rest), mesh)
            self._encoders[key] = embed.Encoder(self.graphdef, params, rest)
        return self._encoders[key]


@dataclasses.dataclass
class TrainedWorkdir:
    """A loaded work dir: ``config`` is the coarse stage's config (data, eval settings)."""

    path: Path
    family: str
    tokenizer: text.WordTokenizer
    coarse: StageModel
    fine: Optional[StageModel]

    @property
    def config(self) -> ml_collections.ConfigDict:
        return self.coarse.config


def _train_hint(stage: str, workdir: Path) -> str:
    return f"train it with python train.py --stage {stage} --workdir {workdir}"


def load_stage(workdir: Path, stage: str, family: str, vocab_size: int) -> Optional[StageModel]:
    """Restore the best checkpoint of ``stage``; None when the stage has no checkpoint."""
    if not wd.has_checkpoints(workdir, stage):
        return None
    ck = wd.checkpointer(workdir, stage)
    ckdir = ck.directory

    def restore(step):
        meta = ck.restore_meta(step)
        ck_family = meta.get("family")
        if ck_family != family:
            raise UserError(f"{ckdir} holds a {ck_family!r} {stage} checkpoint but "
                            f"{workdir / wd.CONFIG_FILE} says {family!r}; evaluate each model "
                            f"family from its own --workdir")
        if "config" not in meta:
            raise UserError(f"{ckdir} step {step}: the checkpoint meta has no config; "
                            f"{_train_hint(stage, workdir)} again")
        config = ml_collections.ConfigDict(meta["config"])
        try:
            graphdef, abstract = wd.abstract_model(config, stage, vocab_size)
        except (ValueError, KeyError, TypeError) as e:
            raise UserError(f"{ckdir} step {step}: its config does not build a {family!r} "
                            f"{stage} model ({one_line(e, 160)})") from None
        model, _, _ = wd.restore(ck, step, abstract, what=f"the {family!r} {stage} model of its "
                                 "config", hint=f"{_train_hint(stage, workdir)} into a fresh "
                                 "--workdir")
        return step, meta, config, graphdef, model

    try:
        # The best step; if it is damaged, the newest good one (said on stderr).
        step, meta, config, graphdef, model = ck.restore_first_good(
            ck.candidates("best"), restore, log=lambda m: print(m, file=sys.stderr, flush=True))
    finally:
        ck.close()
    return StageModel(stage=stage, step=int(step), config=config, meta=meta, graphdef=graphdef,
                      params=model["params"], rest=model["rest"])


def load_workdir(workdir: str | Path, *, need_coarse: bool = True) -> TrainedWorkdir:
    """Load the tokenizer and the best coarse (and, if present, fine) checkpoint of a work dir.

    Raises:
      UserError: no such work dir, no config.json / tokenizer.json, no coarse checkpoint, a
        checkpoint of another family than config.json says, or one that does not fit the model.
    """
    path = Path(workdir).absolute()
    guards.check_workdir(path)  # a file as the work dir, JSON of the wrong shape
    if not path.is_dir():
        raise UserError(f"work dir {path} does not exist; {_train_hint('coarse', path)}")
    cfg_file, tok_file = path / wd.CONFIG_FILE, path / wd.TOKENIZER_FILE
    if not cfg_file.is_file() or not tok_file.is_file():
        missing = cfg_file.name if not cfg_file.is_file() else tok_file.name
        raise UserError(f"{path} is not a trained work dir (no {missing}); "
                        f"{_train_hint('coarse', path)}")
    try:
        family = json.loads(cfg_file.read_text())["model"]["family"]
        tokenizer = text.WordTokenizer.from_json(tok_file.read_text())
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path}: corrupt config.json or tokenizer.json ({one_line(e, 160)}); "
                        f"{_train_hint('coarse', path)} into a fresh --workdir") from None
    coarse = load_stage(path, "coarse", family, tokenizer.vocab_size)
    if coarse is None and need_coarse:
        raise UserError(f"{path} has no coarse checkpoint; {_train_hint('coarse', path)}")
    fine = load_stage(path, "fine", family, tokenizer.vocab_size)
    return TrainedWorkdir(path=path, family=family, tokenizer=tokenizer, coarse=coarse, fine=fine)


def data_dir(config, override: Optional[str], *, log=print) -> Path:
    """``--data`` if given, else the training data of the config (as ``train.py`` resolved it)."""
    if override:
        config = ml_collections.ConfigDict(config.to_dict())
        config.data.dir = str(override)
    return wd.resolve_data_dir(config, log=log)
