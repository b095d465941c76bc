"""``train_and_evaluate(config, workdir, stage)``: the whole training job of one stage.

Work-dir layout (shared by the stages of one model)::

    config.json                 the resolved config of the last stage started
    tokenizer.json              the word vocabulary (built once from the training hints)
    checkpoints/<stage>/        Orbax steps: latest N + the best by the validation metric
    metrics.jsonl, tensorboard/ one row per logged step / evaluation, with "stage"
    curves_<stage>.png          training curves, written at the end
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from mambaplace_jax.data import batching, store, text
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.errors import UserError, one_line
from mambaplace_jax.eval import embed
from mambaplace_jax.eval import metrics as embed_metrics
from mambaplace_jax.models import ModelConfig, build_model
from mambaplace_jax.train import steps
from mambaplace_jax.train.checkpointing import CheckpointError, Checkpointer, NonFiniteStateError
from mambaplace_jax.train.metrics_log import MetricsLog, plot_curves
from mambaplace_jax.train.sharding import data_mesh, replicate, shard_batch
from mambaplace_jax.train.workdir_lock import WorkdirLock

STAGES = ("pointnet", "coarse", "fine")
# What ranks checkpoints per stage, and in which direction.
BEST_METRIC = {"pointnet": ("val_class_acc", "max"), "coarse": ("val_r5", "max"),
               "fine": ("val_mean_error", "min")}


class TrainingError(RuntimeError):
    """The run cannot go on (e.g. a non-finite loss); the last good checkpoint is kept."""


# ----------------------------------------------------------------------------- data

def default_cache_dir(config) -> Path:
    return Path(config.data.cache_dir or os.environ.get("MAMBAPLACE_CACHE")
                or Path.home() / ".cache" / "mambaplace-jax")


def resolve_data_dir(config, *, log=print) -> Path:
    """``config.data.dir``, or the synthetic city of ``config.data.preset`` (generated once)."""
    if config.data.dir:
        path = Path(config.data.dir)
        if not (path / store.MANIFEST).is_file():
            raise UserError(f"--data {path} is not a dataset directory (no {store.MANIFEST}); "
                            "create one with `mambaplace make-synthetic` or "
                            "`mambaplace import-kitti360pose`")
        return path
    from mambaplace_jax.data import synthetic

    path = default_cache_dir(config) / f"synthetic-{config.data.preset}-seed{config.data.synthetic_seed}"
    if not (path / store.MANIFEST).is_file():
        log(f"generating the synthetic {config.data.preset!r} city into {path} (once; cached)")
        synthetic.generate_dataset(path, config.data.preset, config.data.synthetic_seed,
                                   overwrite=True)
    return path


def load_tokenizer(workdir: Path, train_data: SplitData) -> text.WordTokenizer:
    """The work dir's vocabulary; built from the training hints the first time."""
    path = workdir / "tokenizer.json"
    if path.exists():
        return text.WordTokenizer.from_json(path.read_text())
    tok = text.WordTokenizer.build(train_data.sentences())
    path.write_text(tok.to_json())
    return tok


def check_t5_dir(config) -> None:
    if config.model.text.backbone == "t5" and not config.model.text.t5_dir:
        raise UserError("the t5 text backbone needs model.text.t5_dir (train.py: "
                        "--config.model.text.t5_dir=DIR; convert-text2loc: --t5-dir DIR), a "
                        "local Hugging Face T5 directory (e.g. t5-large: config.json, "
                        "model.safetensors, tokenizer files)")


class HintFeatures:
    """Adds frozen T5 features ``hint_t5`` / ``hint_t5_mask`` to batches (backbone ``t5``).

    Every sentence any augmentation can produce is encoded once (770 of them) through the
    on-disk feature cache, then looked up by ``hint_sentence_ids``.
    """

    def __init__(self, config, cache_root: Path):
        from mambaplace_jax.text.feature_cache import T5FeatureCache

        t = config.model.text
        check_t5_dir(config)
        cache = T5FeatureCache(cache_root / "t5-features", t.t5_dir, t.t5_max_len)
        self.features, mask = cache.encode_all(text.all_hint_sentences())
        self.mask = mask.astype(bool)

    def __call__(self, batch: dict) -> dict:
        ids = batch["hint_sentence_ids"]
        return {**batch, "hint_t5": self.features[ids].astype(np.float32),
                "hint_t5_mask": self.mask[ids]}


def make_iterator(stage: str, data: SplitData, config, tokenizer, *, train: bool, batch_size: int,
                  seed: int) -> batching.BatchIterator:
    tc = getattr(config.train, stage)
    kind = {"pointnet": "objects", "coarse": "coarse", "fine": "fine"}[stage]
    kw: dict[str, Any] = dict(seed=seed, shuffle=train, augment=train, drop_last=train,
                              num_points=config.data.num_points,
                              reference_pad_objects=config.model.reference_quirks and stage == "fine")
    if kind != "objects":
        kw.update(tokenizer=tokenizer, max_tokens=config.data.token_len,
                  max_objects=(config.data.max_objects_coarse if kind == "coarse"
                               else config.data.max_objects_fine))
    if train and kind == "coarse":
        kw.update(shuffle_hints=tc.shuffle_hints, flip=tc.flip_poses)
    if train and kind == "fine":
        kw.update(pmc_prob=tc.pmc_prob, pmc_threshold=tc.pmc_threshold,
                  count_threshold=tc.pmc_count_threshold, fine_order=tc.object_order)
    return batching.BatchIterator(data, kind, batch_size, **kw)


# ----------------------------------------------------------------------------- model + state

def make_stage(stage: str, config) -> steps.Stage:
    if stage == "pointnet":
        return steps.Stage("pointnet", steps.pointnet_loss)
    if stage == "coarse":
        return steps.Stage("coarse", steps.make_coarse_loss(config.train.coarse.temperature))
    return steps.Stage("fine", steps.make_fine_loss(config.train.fine.offset_weight))


def build_stage_model(config, stage: str, vocab_size: int) -> nnx.Module:
    cfg = ModelConfig.from_config(config.model, vocab_size=vocab_size)
    return build_model(cfg, stage, rngs=nnx.Rngs(config.seed))


def make_tx(stage_config, params) -> optax.GradientTransformation:
    """Adam with the learning rate as state, so the loop can set the epoch's rate."""
    return optax.inject_hyperparams(
        lambda learning_rate: steps.make_optimizer(learning_rate, stage_config.weight_decay, params)
    )(learning_rate=stage_config.learning_rate)


def epoch_learning_rate(stage: str, tc, epoch: int) -> float:
    """The reference schedules: coarse StepLR per epoch; fine 1e-5 warm-up, then ExponentialLR."""
    if stage == "coarse":
        return tc.learning_rate * tc.lr_gamma ** (epoch // max(tc.lr_step, 1))
    if stage == "fine":
        if epoch < tc.warmup_epochs:
            return tc.warmup_learning_rate
        return tc.learning_rate * tc.lr_gamma ** (epoch - tc.warmup_epochs)
    return tc.learning_rate


def set_learning_rate(opt_state, lr: float):
    opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return opt_state


def load_pointnet_into(model: nnx.Module, pointnet_workdir: str, config, *, log=print) -> None:
    """Initialize ``model.object_encoder.pointnet`` from a ``--stage pointnet`` work dir."""
    if getattr(model.object_encoder, "pointnet", None) is None:
        raise UserError("train.pointnet_checkpoint is set but this model has no PointNet++ "
                        "(model.class_embed is on or 'class' is not an object feature); "
                        "set --config.model.class_embed=false")
    ckdir = Path(pointnet_workdir) / "checkpoints" / "pointnet"
    ck = Checkpointer(str(ckdir), best_metric=BEST_METRIC["pointnet"][0],
                      best_mode=BEST_METRIC["pointnet"][1])
    if ck.best_step() is None:
        raise UserError(f"train.pointnet_checkpoint={pointnet_workdir}: no PointNet checkpoint in "
                        f"{ckdir}; run `python train.py --stage pointnet --workdir {pointnet_workdir}`")
    pn_model = build_stage_model(config, "pointnet", 1)
    g, p, r = steps.split_model(pn_model)
    tx = make_tx(config.train.pointnet, p)
    abstract = steps.TrainState(step=jnp.zeros((), jnp.int32), params=p, rest=r,
                                opt_state=tx.init(p))
    restored, meta = ck.restore_first_good(ck.candidates("best"),
                                           lambda step: ck.restore(step, abstract), log=log)
    nnx.update(model.object_encoder.pointnet, restored.params, restored.rest)
    log(f"PointNet++ initialized from {ckdir} step {int(restored.step)} "
        f"(val class acc {meta.get('metrics', {}).get('val_class_acc', float('nan')):.3f})")
    ck.close()


# ----------------------------------------------------------------------------- evaluation

# Training poses whose in-scene R@5 the coarse validation reports (a fixed sample per run).
TRAIN_DIAGNOSTIC_POSES = 256


class Validator:
    """The stage's validation metrics (names prefixed ``val_``) of a state.

    Coarse adds embedding diagnostics (``metrics.embedding_diagnostics`` on the val split:
    ``val_pos_cos``, ``val_text_cos``, ``val_text_pr``, ``val_cell_pr``) and ``train_scene_r5``,
    the R@5 of a fixed sample of training poses among the cells of their scene, so a run that
    fits the in-batch loss without ranking the map shows it while it trains.
    Built once per run, so its jitted functions compile once, not at every epoch.
    """

    def __init__(self, stage: str, graphdef, val: SplitData, config, tokenizer,
                 features: Optional[HintFeatures], train: Optional[SplitData] = None):
        self.stage, self.val, self.config, self.tokenizer = stage, val, config, tokenizer
        self.features, self.train = features, train
        self.encoder = embed.Encoder(graphdef, None, None) if stage == "coarse" else None
        self.eval_step = jax.jit(steps.make_eval_step(graphdef, make_stage(stage, config)))
        if train is not None:
            n = min(TRAIN_DIAGNOSTIC_POSES, train.num_poses)
            self.train_poses = np.sort(np.random.default_rng(config.seed).choice(
                train.num_poses, n, replace=False))

    def __call__(self, state: steps.TrainState) -> dict[str, float]:
        config = self.config
        if self.encoder is not None:
            self.encoder.params, self.encoder.rest = state.params, state.rest
            res = embed.evaluate_retrieval(self.encoder, self.val, config, self.tokenizer,
                                           features=self.features)
            out = {f"val_r{k}": v for k, v in res["retrieval_recall"].items()}
            out.update({f"val_{k}": v for k, v in embed_metrics.embedding_diagnostics(
                res["text_emb"], res["cell_emb"], self.val.pose_cell).items()})
            if self.train is not None:
                out["train_scene_r5"] = embed.scene_recall(
                    self.encoder, self.train, config, self.tokenizer, self.train_poses, k=5,
                    features=self.features)
            return out
        it = make_iterator(self.stage, self.val, config, self.tokenizer, train=False,
                           batch_size=config.eval.batch_size, seed=config.seed)
        mesh = data_mesh(config.eval.batch_size)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(it.batches_per_epoch):
            batch = next(it)
            n = int(batch["valid"].sum())
            if self.features is not None:
                batch = self.features(batch)
            for k, v in self.eval_step(state, shard_batch(batch, mesh)).items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            count += n
        return {f"val_{k}": v / max(count, 1) for k, v in sums.items()}


# ----------------------------------------------------------------------------- the job

def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, stage: str, *,
                       resume: bool = False, log=print) -> dict[str, float]:
    """Train one stage; returns the final validation metrics.

    One writer per work dir (``WorkdirLock``). SIGTERM / SIGINT save a checkpoint at the current
    step and raise ``Preempted``; ``resume`` then continues exactly, as after SIGKILL. On resume
    a damaged newest step is reported, moved to ``checkpoints/<stage>.corrupt/`` and the newest
    good one is used.
    """
    if stage not in STAGES:
        raise UserError(f"--stage must be one of {STAGES}")
    if stage != "pointnet":
        check_t5_dir(config)
    workdir = Path(workdir).absolute()
    if workdir.exists() and not workdir.is_dir():
        raise UserError(f"--workdir {workdir} is a file, not a folder; choose another --workdir")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        probe = workdir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UserError(f"work dir {workdir} is not writable ({e.strerror}); choose another "
                        "--workdir") from None
    with WorkdirLock(workdir):
        return _train(config, workdir, stage, resume=resume, log=log)


def _train(config, workdir: Path, stage: str, *, resume: bool, log) -> dict[str, float]:
    ckdir = workdir / "checkpoints" / stage
    metric_name, mode = BEST_METRIC[stage]
    if ckdir.exists() and any(ckdir.iterdir()) and not resume:
        raise UserError(f"{ckdir} already holds a {stage} run; pass --resume to continue it or "
                        "choose another --workdir")
    _check_family(workdir, config)

    data_dir = resolve_data_dir(config, log=log)
    dataset = store.load_dataset(data_dir)
    train_data, val_data = SplitData(dataset, "train"), SplitData(dataset, "val")
    # T5 first: a T5 directory without weights fails before anything is written.
    features = (HintFeatures(config, default_cache_dir(config))
                if config.model.text.backbone == "t5" and stage != "pointnet" else None)
    tokenizer = load_tokenizer(workdir, train_data)

    tc = getattr(config.train, stage)
    it = make_iterator(stage, train_data, config, tokenizer, train=True,
                       batch_size=tc.batch_size, seed=config.seed)
    total = it.batches_per_epoch * tc.epochs
    if config.train.max_steps > 0:
        total = min(total, config.train.max_steps)
    if total <= 0:
        raise UserError(f"train.{stage}.epochs={tc.epochs} gives no training step; set "
                        f"--config.train.{stage}.epochs to 1 or more")
    model = build_stage_model(config, stage, tokenizer.vocab_size)
    if stage != "pointnet" and config.train.pointnet_checkpoint:
        load_pointnet_into(model, config.train.pointnet_checkpoint, config, log=log)
    elif stage != "pointnet" and getattr(model.object_encoder, "pointnet", None) is not None:
        log("PointNet++ starts from scratch (no train.pointnet_checkpoint given)")
    graphdef, params, rest = steps.split_model(model)
    del model
    tx = make_tx(tc, params)
    state = steps.TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest,
                             opt_state=tx.init(params))
    ck = Checkpointer(str(ckdir), keep=config.train.keep_checkpoints, best_metric=metric_name,
                      best_mode=mode)
    if resume and ck.steps():
        state = _resume(ck, state, it, stage, log)
    elif resume:
        log(f"--resume: no checkpoint in {ckdir} yet, starting from scratch")
    # Only now that the run's state fits: a failed resume leaves the old config.json as it was.
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=1, sort_keys=True))

    mesh = data_mesh(tc.batch_size)
    state = replicate(state, mesh)
    rng = jax.random.PRNGKey(config.seed)
    train_step = jax.jit(steps.make_train_step(graphdef, tx, make_stage(stage, config)),
                         donate_argnums=0)
    warmup_steps = it.batches_per_epoch * tc.get("warmup_epochs", 0)
    metrics_log = MetricsLog(workdir)
    validator = Validator(stage, graphdef, val_data, config, tokenizer, features,
                          train=train_data if stage == "coarse" else None)
    source = batching.Prefetch(it, depth=config.data.prefetch) if config.data.prefetch else it
    log(f"training {config.model.family} {stage} on {data_dir} -> {workdir} "
        f"({total} steps, batch {tc.batch_size}, {mesh.devices.size} device(s))")
    val_metrics: dict[str, float] = {}
    step = int(state.step)
    bar = tqdm(total=total, initial=step, desc=f"{stage}", unit="step", dynamic_ncols=True,
               disable=None)
    t_last, n_last = time.perf_counter(), 0

    def save(metrics):
        try:
            ck.save(step, state, _meta(source, stage, config, metrics), metrics=metrics)
        except NonFiniteStateError as e:
            raise TrainingError(f"{e} ({stage}); the last good checkpoint is kept in {ckdir}; "
                                f"lower --config.train.{stage}.learning_rate and --resume") from None

    try:
        with StopSignals() as stop:
            while step < total:
                epoch = step // it.batches_per_epoch
                if warmup_steps and step == warmup_steps:
                    state = state.replace(opt_state=replicate(tx.init(state.params), mesh))
                state = state.replace(opt_state=set_learning_rate(
                    state.opt_state, epoch_learning_rate(stage, tc, epoch)))
                batch = next(source)
                if features is not None:
                    batch = features(batch)
                # The state is donated: a non-finite loss stops before anything is saved, so the
                # checkpoints on disk stay the last good ones.
                state, metrics = train_step(state, shard_batch(batch, mesh), rng)
                step += 1
                loss = float(metrics["loss"])
                if not math.isfinite(loss):
                    raise TrainingError(f"non-finite loss ({loss}) at {stage} step {step}; "
                                        f"stopped. The last good checkpoint is kept in {ckdir}; "
                                        f"lower --config.train.{stage}.learning_rate and --resume")
                n_last += int(batch["valid"].sum())
                if step % config.train.log_every == 0 or step == total:
                    dt = time.perf_counter() - t_last
                    row = {"step": step, "stage": stage, "epoch": epoch,
                           "lr": float(state.opt_state.hyperparams["learning_rate"]),
                           "samples_per_s": n_last / max(dt, 1e-9),
                           **{k: float(v) for k, v in metrics.items()}}
                    metrics_log.write(row)
                    bar.set_postfix(loss=f"{loss:.4f}", sps=f"{row['samples_per_s']:.0f}")
                    t_last, n_last = time.perf_counter(), 0
                bar.update(1)
                end_of_epoch = step % it.batches_per_epoch == 0 or step == total
                if end_of_epoch:
                    val_metrics = validator(state)
                    metrics_log.write({"step": step, "stage": stage, "split": "val",
                                       "epoch": epoch, **val_metrics})
                    log(f"{stage} epoch {epoch + 1}: " + ", ".join(
                        f"{k}={v:.4f}" for k, v in sorted(val_metrics.items())))
                stopping = stop.signal  # read once: a signal from here on waits a step
                if end_of_epoch or step % tc.checkpoint_every == 0 or stopping:
                    save(val_metrics if end_of_epoch else None)
                if stopping and step < total:
                    raise Preempted(f"stopped by {stop.signal} at {stage} step {step}; the "
                                    f"checkpoint is saved in {ckdir}; continue with --resume")
        best = ck.best_step()
    finally:
        bar.close()
        if source is not it:
            source.close()
        metrics_log.close()
        ck.close()
    plot_curves(metrics_log.rows(), workdir / f"curves_{stage}.png", stage=stage)
    log(f"done: {stage} -> {workdir} (best checkpoint: step {best})")
    return val_metrics


def _resume(ck: Checkpointer, state: steps.TrainState, it, stage: str, log) -> steps.TrainState:
    """The newest good step of ``ck`` restored into ``state``'s structure; ``it`` moved to it."""
    def restore(step):
        try:
            restored, meta = ck.restore(step, state)
        except CheckpointError:
            raise
        except Exception as e:  # noqa: BLE001 - Orbax raises many types for a misfit tree
            raise UserError(f"{ck.step_dir(step)} does not fit the {stage} model of this config "
                            f"({one_line(e)[:200]}); resume with the config the run was started "
                            "with, or train into a fresh --workdir") from None
        try:
            it.restore(meta["iterator"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{ck.step_dir(step)}: its data position does not fit this config "
                            f"({one_line(e)}); resume with the config the run was started "
                            "with") from None
        return restored

    restored = ck.restore_first_good(ck.candidates("latest"), restore, log=log, quarantine=True)
    log(f"resumed {stage} from {ck.directory} step {int(restored.step)}")
    return restored


class Preempted(RuntimeError):
    """SIGTERM / SIGINT stopped the run after saving a checkpoint; ``--resume`` continues it."""


class StopSignals:
    """Within ``with``, SIGTERM / SIGINT only set ``.signal`` (their name), so the loop can save
    a checkpoint and stop between steps. Outside the main thread it does nothing."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signal: Optional[str] = None
        self._old: dict = {}

    def _on_signal(self, signum, frame) -> None:
        self.signal = signal.Signals(signum).name

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)


def _meta(source, stage, config, metrics) -> dict:
    return {"iterator": source.state(), "stage": stage, "family": config.model.family,
            "config": json.loads(config.to_json_best_effort()), "metrics": metrics or {}}


def _check_family(workdir: Path, config) -> None:
    """A work dir holds one model family; mixing them would load incompatible checkpoints."""
    path = workdir / "config.json"
    if path.exists():
        old = json.loads(path.read_text()).get("model", {}).get("family")
        if old and old != config.model.family:
            raise UserError(f"work dir {workdir} holds a {old!r} model, not {config.model.family!r}; "
                            "choose another --workdir")
