"""``train_and_evaluate(config, workdir, stage)``: the whole training job of one stage.

What it writes is the work-dir layout of ``mambaplace_jax.workdir``.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from mambaplace_jax import config_keys, workdir as wd
from mambaplace_jax.checkpointing import Checkpointer, NonFiniteStateError
from mambaplace_jax.data import batching, store, text
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.errors import Preempted, ProcessLost, TrainingError, UserError, one_line
from mambaplace_jax.eval import embed
from mambaplace_jax.eval import metrics as embed_metrics
from mambaplace_jax.files import check_own_files, write_atomic
from mambaplace_jax.models import STAGES, merge, split_model
from mambaplace_jax.models.object_encoder import slots_transform
from mambaplace_jax.parallel import (any_process, data_mesh, fetch, is_primary, local,
                                     process_lost, process_rows, replicate, shard_batch)
from mambaplace_jax.train import steps
from mambaplace_jax.train.metrics_log import METRICS_FILE, MetricsLog, plot_curves
from mambaplace_jax.train.workdir_lock import LOCK_NAME, WorkdirLock


# ----------------------------------------------------------------------------- data

def load_tokenizer(workdir: Path, train_data: SplitData) -> text.WordTokenizer:
    """The work dir's vocabulary; built from the training hints the first time."""
    path = workdir / wd.TOKENIZER_FILE
    if path.exists():
        return text.WordTokenizer.from_json(path.read_text())
    tok = text.WordTokenizer.build(train_data.sentences())  # the same in every process
    if is_primary():  # atomic: another process never reads half a file
        write_atomic(path, lambda f: f.write(tok.to_json()), text=True)
    return tok


def make_iterator(stage: str, data: SplitData, config, tokenizer, *, train: bool, batch_size: int,
                  seed: int, rows: Optional[tuple[int, int]] = None) -> batching.BatchIterator:
    tc = getattr(config.train, stage)
    kind = {"pointnet": "objects", "coarse": "coarse", "fine": "fine"}[stage]
    kw: dict[str, Any] = dict(seed=seed, shuffle=train, augment=train, drop_last=train, rows=rows,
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
        return steps.Stage("pointnet", steps.make_pointnet_loss(config.model.pointnet.fps_start))
    if stage == "coarse":
        return steps.Stage("coarse", steps.make_coarse_loss(config.train.coarse.temperature))
    return steps.Stage("fine", steps.make_fine_loss(config.train.fine.offset_weight))


def make_tx(stage: str, tc, params, batches_per_epoch: int, *,
            freeze_pointnet: bool = False) -> optax.GradientTransformation:
    """Adam (AdamW with a decay) whose learning rate follows the stage's schedule on the step
    count, inside the optimizer: the host never writes the rate into the state.

    ``opt_state.count`` is the global step (``reset_moments`` keeps it, ``_resume`` sets it), and
    ``opt_state.hyperparams["learning_rate"]`` is the rate of the latest update (what is logged).
    ``freeze_pointnet``: the object encoder's PointNet++ parameters never change
    (``steps.make_optimizer``).
    """
    return optax.inject_hyperparams(
        lambda learning_rate: steps.make_optimizer(learning_rate, tc.weight_decay, params,
                                                   freeze_pointnet=freeze_pointnet)
    )(learning_rate=learning_rate_schedule(stage, tc, batches_per_epoch))


def learning_rate_schedule(stage: str, tc, batches_per_epoch: int):
    """``step -> rate`` of ``epoch_learning_rate`` at epoch ``step // batches_per_epoch``: a
    per-epoch table (float32, the values the host computes) indexed on the device."""
    table = jnp.asarray([epoch_learning_rate(stage, tc, e) for e in range(max(tc.epochs, 1))],
                        jnp.float32)

    def schedule(count):
        return table[jnp.minimum(count // batches_per_epoch, table.shape[0] - 1)]

    return schedule


def epoch_learning_rate(stage: str, tc, epoch: int) -> float:
    """The reference schedules: coarse StepLR per epoch; fine 1e-5 warm-up, then ExponentialLR."""
    if stage == "coarse":
        return tc.learning_rate * tc.lr_gamma ** (epoch // max(tc.lr_step, 1))
    if stage == "fine":
        if epoch < tc.warmup_epochs:
            return tc.warmup_learning_rate
        return tc.learning_rate * tc.lr_gamma ** (epoch - tc.warmup_epochs)
    return tc.learning_rate


def reset_moments(opt_state, tx: optax.GradientTransformation, params):
    """A fresh Adam state (the fine stage after its warm-up, as the reference re-creates its
    optimizer), keeping the step count the schedule reads."""
    return opt_state._replace(inner_state=tx.init(params).inner_state)


@jax.jit
def _first_non_finite(first: jax.Array, loss: jax.Array, step: jax.Array) -> jax.Array:
    """The first step whose loss was not finite (-1 while none): tracked on the device, so the
    loop reads it only when it logs, validates or saves."""
    return jnp.where((first < 0) & ~jnp.isfinite(loss), step, first)


def load_pointnet_into(model: nnx.Module, pointnet_workdir: str, config, *, log=print) -> None:
    """Initialize ``model.object_encoder.pointnet`` from a ``--stage pointnet`` work dir."""
    if getattr(model.object_encoder, "pointnet", None) is None:
        raise UserError(f"{config_keys.POINTNET_CHECKPOINT} is set but this model has no "
                        "PointNet++ (model.class_embed is on or 'class' is not an object feature); "
                        f"set {config_keys.flag(config_keys.CLASS_EMBED, 'false')}")
    ck = wd.checkpointer(pointnet_workdir, "pointnet")
    try:
        if ck.best_step() is None:
            raise UserError(f"{config_keys.POINTNET_CHECKPOINT}={pointnet_workdir}: no PointNet "
                            f"checkpoint in {ck.directory}; run `python train.py --stage pointnet "
                            f"--workdir {pointnet_workdir}`")
        _, abstract = wd.abstract_model(config, "pointnet", 1)
        step, (restored, _, meta) = ck.restore_first_good(
            ck.candidates("best"), lambda step: (step, wd.restore(
                ck, step, abstract, what="the PointNet++ of this config",
                hint="train it with the same config")), log=log)
    finally:
        ck.close()
    nnx.update(model.object_encoder.pointnet, restored["params"], restored["rest"])
    log(f"PointNet++ initialized from {ck.directory} step {step} "
        f"(val class acc {meta.get('metrics', {}).get('val_class_acc', float('nan')):.3f})")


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
                 features: Optional[Callable], train: Optional[SplitData] = None):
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
        wd.check_t5_dir(config)
    workdir = Path(workdir).absolute()
    if workdir.exists() and not workdir.is_dir():
        raise UserError(f"--workdir {workdir} is a file, not a folder; choose another --workdir")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        probe = workdir / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UserError(f"work dir {workdir} is not writable ({e.strerror}); choose another "
                        "--workdir") from None
    check_own_files(workdir / name for name in (wd.CONFIG_FILE, wd.TOKENIZER_FILE, METRICS_FILE,
                                                LOCK_NAME, f"curves_{stage}.png"))
    # One writer per work dir; in a multi-process run the processes share it, process 0 holds
    # the lock and writes the files that are not checkpoints.
    with WorkdirLock(workdir) if is_primary() else contextlib.nullcontext():
        return _train(config, workdir, stage, resume=resume,
                      log=log if is_primary() else (lambda *_: None))


def _train(config, workdir: Path, stage: str, *, resume: bool, log) -> dict[str, float]:
    ckdir = wd.checkpoint_dir(workdir, stage)
    if ckdir.exists() and any(ckdir.iterdir()) and not resume:
        raise UserError(f"{ckdir} already holds a {stage} run; pass --resume to continue it or "
                        "choose another --workdir")
    _check_family(workdir, config)

    data_dir = wd.resolve_data_dir(config, log=log)
    dataset = store.load_dataset(data_dir)
    train_data, val_data = SplitData(dataset, "train"), SplitData(dataset, "val")
    whole, train_data = train_data, train_data.fraction(config.data.train_fraction)
    log(f"{config_keys.TRAIN_FRACTION}={config.data.train_fraction:g}: {train_data.num_poses} of "
        f"{whole.num_poses} poses, {train_data.num_cells} of {whole.num_cells} cells")
    # T5 first: a T5 directory without weights fails before anything is written.
    # Validation feeds the features as evaluation does (reference_quirks: per query).
    features = wd.hint_features(config, train=True) if stage != "pointnet" else None
    val_features = features.with_reference_length(
        "query" if config.model.reference_quirks else None) if features is not None else None
    tokenizer = load_tokenizer(workdir, train_data)

    tc = getattr(config.train, stage)
    mesh = data_mesh(tc.batch_size, all_processes=True)
    it = make_iterator(stage, train_data, config, tokenizer, train=True,
                       batch_size=tc.batch_size, seed=config.seed,
                       rows=process_rows(tc.batch_size) if jax.process_count() > 1 else None)
    total = it.batches_per_epoch * tc.epochs
    if config.train.max_steps > 0:
        total = min(total, config.train.max_steps)
    if total <= 0:
        raise UserError(f"{config_keys.stage_key(stage, 'epochs')}={tc.epochs} gives no "
                        f"training step; set {config_keys.flag(config_keys.stage_key(stage, 'epochs'))} "
                        "to 1 or more")
    model = wd.build_stage_model(config, stage, tokenizer.vocab_size)
    freeze = _pointnet_frozen(config, stage, model, log)
    if stage != "pointnet" and config.train.pointnet_checkpoint:
        load_pointnet_into(model, config.train.pointnet_checkpoint, config, log=log)
    elif freeze:
        log(f"{config_keys.POINTNET_FREEZE} without {config_keys.POINTNET_CHECKPOINT}: PointNet++ "
            "stays frozen at its random initialisation")
    elif stage != "pointnet" and getattr(model.object_encoder, "pointnet", None) is not None:
        log("PointNet++ starts from scratch (no train.pointnet_checkpoint given)")
    graphdef, params, rest = split_model(model)
    del model
    tx = make_tx(stage, tc, params, it.batches_per_epoch, freeze_pointnet=freeze)
    state = steps.TrainState.create(params, rest, tx)
    ck = wd.checkpointer(workdir, stage, keep=config.train.keep_checkpoints)
    if resume and ck.steps():
        state = _resume(ck, state, it, stage, log)
    elif resume:
        log(f"--resume: no checkpoint in {ckdir} yet, starting from scratch")
    # The coarse training batches carry the frozen features, computed from the PointNet++ this
    # run trains with: the one loaded above or, on resume, the checkpoint's.
    pointnet_features = None
    if freeze and stage == "coarse":
        pointnet = merge(graphdef, state.params, state.rest).object_encoder.pointnet
        pointnet_features = wd.pointnet_features(config, pointnet, train_data, data_dir, log=log)
        del pointnet
    # Only now that the run's state fits: a failed resume leaves the old config.json as it was.
    if is_primary():
        write_atomic(workdir / wd.CONFIG_FILE, lambda f: f.write(
            config.to_json_best_effort(indent=1, sort_keys=True)), text=True)
    state = replicate(state, mesh)
    rng = replicate(jax.random.PRNGKey(config.seed), mesh)
    train_step = jax.jit(steps.make_train_step(graphdef, tx, make_stage(stage, config)),
                         donate_argnums=0)
    warmup_steps = it.batches_per_epoch * tc.get("warmup_epochs", 0)
    metrics_log = MetricsLog(workdir, enabled=is_primary())
    validator = Validator(stage, graphdef, val_data, config, tokenizer, val_features,
                          train=train_data if stage == "coarse" else None)
    processes = jax.process_count()
    source = batching.Prefetch(it, depth=config.data.prefetch) if config.data.prefetch else it
    # PointNet++ skips padded objects; slots index a whole batch, so not with several processes.
    add_slots = (slots_transform(config.model, stage, bucket=math.lcm(64, mesh.devices.size),
                                 pointnet_cached=pointnet_features is not None)
                 if processes == 1 else None)
    log(f"training {config.model.family} {stage} on {data_dir} -> {workdir} "
        f"({total} steps, batch {tc.batch_size}, {mesh.devices.size} device(s))")
    val_metrics: dict[str, float] = {}
    step = int(fetch(state.step))
    bar = tqdm(total=total, initial=step, desc=f"{stage}", unit="step", dynamic_ncols=True,
               disable=None if is_primary() else True)
    t_last, n_last = time.perf_counter(), 0

    lower_lr = f"lower {config_keys.flag(config_keys.stage_key(stage, 'learning_rate'))} and --resume"

    def save(metrics):
        model_item, train_item = steps.checkpoint_items(state)
        try:
            ck.save(step, model_item, wd.meta(stage, config, iterator=source.state(),
                                              metrics=metrics), train=train_item, metrics=metrics)
        except NonFiniteStateError as e:
            raise TrainingError(f"{e} ({stage}); the last good checkpoint is kept in {ckdir}; "
                                f"{lower_lr}") from None

    first_bad = replicate(jnp.asarray(-1, jnp.int32), mesh)

    def check_loss():
        """Stop on a non-finite loss before anything reads or saves the state it produced."""
        if (bad := int(fetch(first_bad))) >= 0:
            raise TrainingError(f"non-finite loss at {stage} step {bad}; stopped. The last good "
                                f"checkpoint is kept in {ckdir}; {lower_lr}")

    try:
        with StopSignals() as stop:
            while step < total:
                epoch = step // it.batches_per_epoch
                if warmup_steps and step == warmup_steps:
                    state = state.replace(opt_state=replicate(
                        reset_moments(state.opt_state, tx, state.params), mesh))
                batch = next(source)
                if features is not None:
                    batch = features(batch)
                if pointnet_features is not None:
                    batch = pointnet_features(batch)
                if add_slots is not None:
                    batch = add_slots(batch)
                # The hot path never waits on the device nor copies to it implicitly: the batch
                # goes over explicitly, the loss is checked on the device (read when used).
                global_batch = shard_batch(batch, mesh)
                with jax.transfer_guard_host_to_device("disallow"):
                    state, metrics = train_step(state, global_batch, rng)
                    first_bad = _first_non_finite(first_bad, metrics["loss"], state.step)
                step += 1
                n_last += int(batch["valid"].sum()) * processes  # the global batch's
                end_of_epoch = step % it.batches_per_epoch == 0 or step == total
                if step % config.train.log_every == 0 or step == total:
                    check_loss()
                    got = fetch({**metrics, "lr": state.opt_state.hyperparams["learning_rate"]})
                    dt = time.perf_counter() - t_last
                    row = {"step": step, "stage": stage, "epoch": epoch, "lr": float(got.pop("lr")),
                           "samples_per_s": n_last / max(dt, 1e-9),
                           **{k: float(v) for k, v in got.items()}}
                    metrics_log.write(row)
                    bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{row['samples_per_s']:.0f}")
                    t_last, n_last = time.perf_counter(), 0
                bar.update(1)
                if end_of_epoch:
                    check_loss()
                    val_metrics = validator(local(state))  # each process validates whole
                    metrics_log.write({"step": step, "stage": stage, "split": "val",
                                       "epoch": epoch, **val_metrics})
                    log(f"{stage} epoch {epoch + 1}: " + ", ".join(
                        f"{k}={v:.4f}" for k, v in sorted(val_metrics.items())))
                # Read once (a signal from here on waits a step). Several processes must agree
                # to save together: they compare at log and checkpoint steps only.
                boundary = end_of_epoch or step % tc.checkpoint_every == 0
                stopping = (stop.signal if processes == 1 else any_process(
                    stop.signal, every=boundary or step % config.train.log_every == 0))
                if boundary or stopping:
                    check_loss()
                    save(val_metrics if end_of_epoch else None)
                if stopping and step < total:
                    raise Preempted(f"stopped by {stopping} at {stage} step {step}; the "
                                    f"checkpoint is saved in {ckdir}; continue with --resume")
        best = ck.best_step()
    except Exception as e:  # noqa: BLE001 - a failed collective is not always a JaxRuntimeError
        if processes == 1 or isinstance(e, UserError) or not process_lost(e):
            raise
        raise ProcessLost(f"another process of this {processes}-process run stopped or cannot be "
                          f"reached ({one_line(e, 200)}); the processes wait for each other "
                          f"--distributed-timeout seconds. The last checkpoint is in {ckdir}: "
                          "start all processes again with --resume") from None
    finally:
        bar.close()
        if source is not it:
            source.close()
        metrics_log.close()
        ck.close()
    if is_primary():
        plot_curves(metrics_log.rows(), workdir / f"curves_{stage}.png", stage=stage)
    log(f"done: {stage} -> {workdir} (best checkpoint: step {best})")
    return val_metrics


def _resume(ck: Checkpointer, state: steps.TrainState, it, stage: str, log) -> steps.TrainState:
    """The newest good step of ``ck`` restored into ``state``'s structure; ``it`` moved to it."""
    fresh = ("resume with the config the run was started with, or train into a fresh --workdir")
    model_target, train_target = steps.checkpoint_items(state)

    def restore(step):
        model, train, meta = wd.restore(ck, step, model_target, train_target,
                                        what=f"the {stage} model of this config", hint=fresh)
        if train is None:  # converted weights: no optimizer state, so a fresh one at their step
            log(f"{ck.step_dir(step)} holds no optimizer state; starting a fresh one")
            train = {**train_target, "step": jnp.asarray(step, jnp.int32)}
        try:
            it.restore(meta["iterator"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{ck.step_dir(step)}: its data position does not fit this config "
                            f"({one_line(e)}); resume with the config the run was started "
                            "with") from None
        # The schedule reads the optimizer's count as the global step; steps saved before the
        # schedule moved into the optimizer may hold another count (reset after a warm-up).
        # A copy: the step and the count must not share a buffer (the state is donated).
        opt_state = train["opt_state"]._replace(count=jnp.array(train["step"], jnp.int32,
                                                                copy=True))
        return steps.TrainState(step=train["step"], params=model["params"], rest=model["rest"],
                                opt_state=opt_state)

    restored = ck.restore_first_good(ck.candidates("latest"), restore, log=log, quarantine=True)
    log(f"resumed {stage} from {ck.directory} step {int(restored.step)}")
    return restored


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


def _pointnet_frozen(config, stage: str, model: nnx.Module, log) -> bool:
    """Whether this run freezes a PointNet++ (``train.pointnet_freeze``; never the pointnet
    stage itself, which trains it); a flag that finds no PointNet++ to freeze is logged."""
    if stage == "pointnet" or not config.train.pointnet_freeze:
        return False
    if getattr(model.object_encoder, "pointnet", None) is None:
        log(f"{config_keys.POINTNET_FREEZE}: this model runs no PointNet++ "
            f"({config_keys.CLASS_EMBED}=true); nothing to freeze")
        return False
    return True


def _check_family(workdir: Path, config) -> None:
    """A work dir holds one model family; mixing them would load incompatible checkpoints."""
    old = wd.read_family(workdir)
    if old and old != config.model.family:
        raise UserError(f"work dir {workdir} holds a {old!r} model, not {config.model.family!r}; "
                        "choose another --workdir")
