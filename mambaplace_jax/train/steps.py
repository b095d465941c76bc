"""The functional core: a plain-pytree train state and pure, jitted train / eval steps.

The model is split once into ``graphdef`` (static), ``params`` (``nnx.Param``) and ``rest``
(BatchNorm statistics and any other variables). A step is a pure function of
``(state, batch, rng)``; the dropout / FPS key is ``fold_in(rng, state.step)``, so a resumed
run draws exactly the keys the uninterrupted run would have drawn.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax import nnx

from mambaplace_jax.models import merge
from mambaplace_jax.nn.pointnet import training_fps_start
from mambaplace_jax.train import losses
from mambaplace_jax.workdir import model_item


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    rest: Any
    opt_state: Any

    @classmethod
    def create(cls, params, rest, tx: optax.GradientTransformation) -> "TrainState":
        """Step 0 with a fresh optimizer state."""
        return cls(step=jnp.zeros((), jnp.int32), params=params, rest=rest,
                   opt_state=tx.init(params))


def checkpoint_items(state: TrainState) -> tuple[dict, dict]:
    """The ``model`` and ``train`` checkpoint items of a state (see ``checkpointing``)."""
    return model_item(state.params, state.rest), {"step": state.step, "opt_state": state.opt_state}


@dataclasses.dataclass(frozen=True)
class Stage:
    """How one training stage computes its loss from a merged model and a batch.

    ``loss(model, batch, rng, train) -> (loss, metrics)``; ``metrics`` are scalars to log.
    """

    name: str
    loss: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]


def _accuracy(logits, labels, valid):
    hit = (jnp.argmax(logits, -1) == labels) & valid
    return hit.sum() / jnp.maximum(valid.sum(), 1)


def make_pointnet_loss(fps_start: str):
    """Class + colour cross-entropy of the PointNet classifier on a batch of objects.

    ``fps_start`` (``model.pointnet.fps_start``): "random" draws the FPS starts per object and
    stage in each training step, as the reference (``random_start=True``); "first", and every
    evaluation (no rng), start at point 0.
    """

    def pointnet_loss(model, batch, rng, train):
        valid = batch["valid"]
        key = None if rng is None else jax.random.fold_in(rng, 7)
        starts = training_fps_start(fps_start, key, batch["xyz"].shape[:-2],
                                    batch["xyz"].shape[-2])
        out = model(batch["xyz"], batch["rgb"], object_mask=valid, fps_start=starts,
                    train=train, rng=rng)
        l_cls = losses.cross_entropy(out["class_logits"], batch["object_label"], valid)
        l_col = losses.cross_entropy(out["color_logits"], batch["object_color_label"], valid)
        return l_cls + l_col, {
            "class_loss": l_cls, "color_loss": l_col,
            "class_acc": _accuracy(out["class_logits"], batch["object_label"], valid),
            "color_acc": _accuracy(out["color_logits"], batch["object_color_label"], valid)}

    return pointnet_loss


def make_coarse_loss(temperature: float):
    def coarse_loss(model, batch, rng, train):
        text, cells = model(batch, train=train, rng=rng)
        loss = losses.contrastive_loss(text, cells, batch["valid"], temperature)
        return loss, {"pos_sim": jnp.sum(jnp.where(batch["valid"], (text * cells).sum(-1), 0))
                      / jnp.maximum(batch["valid"].sum(), 1)}
    return coarse_loss


def make_fine_loss(offset_weight: float):
    def fine_loss(model, batch, rng, train):
        pred = model(batch, train=train, rng=rng)
        loss = losses.offset_loss(pred, batch["pose_xy"], batch["valid"], offset_weight)
        err = jnp.linalg.norm(pred - batch["pose_xy"], axis=-1)
        return loss, {"mean_error": jnp.sum(jnp.where(batch["valid"], err, 0))
                      / jnp.maximum(batch["valid"].sum(), 1)}
    return fine_loss


def make_train_step(graphdef, tx: optax.GradientTransformation, stage: Stage):
    """``train_step(state, batch, rng) -> (state, metrics)``; jit it with ``donate_argnums=0``."""

    def train_step(state: TrainState, batch: dict, rng: jax.Array):
        key = jax.random.fold_in(rng, state.step)

        def loss_fn(params):
            model = merge(graphdef, params, state.rest)
            loss, metrics = stage.loss(model, batch, key, True)
            return loss, (metrics, nnx.state(model, nnx.Not(nnx.Param)))

        (loss, (metrics, rest)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "loss": loss, "grad_norm": optax.global_norm(grads)}
        return TrainState(step=state.step + 1, params=params, rest=rest, opt_state=opt_state), metrics

    return train_step


def make_eval_step(graphdef, stage: Stage):
    """``eval_step(state, batch) -> metrics`` in eval mode (running BatchNorm stats, no dropout)."""

    def eval_step(state: TrainState, batch: dict):
        model = merge(graphdef, state.params, state.rest)
        loss, metrics = stage.loss(model, batch, None, False)
        return {**metrics, "loss": loss}

    return eval_step


def no_decay_mask(params) -> Any:
    """True where weight decay applies: not ``A_log``, ``D``, biases, norms or BatchNorm."""
    skip = ("A_log", "D", "bias", "scale", "dt_bias")

    def decays(path, _):
        names = [str(getattr(k, "key", getattr(k, "name", k))) for k in path]
        leaf = next((n for n in reversed(names) if n not in ("value",)), "")
        return not (leaf in skip or any("norm" in n.lower() or n == "bn" for n in names))

    return jax.tree_util.tree_map_with_path(decays, params)


FROZEN_POINTNET = ("object_encoder", "pointnet")  # the path of a frozen PointNet++'s params


def pointnet_mask(params) -> Any:
    """True on the parameters of the object encoder's PointNet++ (``object_encoder/pointnet``)."""
    def under(path, _):
        names = [str(getattr(k, "key", getattr(k, "name", k))) for k in path]
        return tuple(names[:len(FROZEN_POINTNET)]) == FROZEN_POINTNET

    return jax.tree_util.tree_map_with_path(under, params)


def make_optimizer(learning_rate, weight_decay: float, params, *,
                   freeze_pointnet: bool = False) -> optax.GradientTransformation:
    """Adam (the reference), or AdamW with the decay mask when ``weight_decay`` > 0.

    ``freeze_pointnet`` (``train.pointnet_freeze``): the PointNet++ parameters get a zero update
    and no optimizer state. Their gradient is zero already (the frozen PointNet++ is under
    ``stop_gradient`` or does not run), but AdamW's decay would still move them.
    """
    if weight_decay > 0:
        tx = optax.adamw(learning_rate, weight_decay=weight_decay, mask=no_decay_mask(params))
    else:
        tx = optax.adam(learning_rate)
    if not freeze_pointnet:
        return tx
    labels = jax.tree.map(lambda frozen: "frozen" if frozen else "trained", pointnet_mask(params))
    return optax.multi_transform({"trained": tx, "frozen": optax.set_to_zero()}, labels)
