"""Behaviour cloning: fit the actor's mean to the executed (filtered) actions of the teacher.

The dataset is the accepted episodes of the collected shards, cut into windows by
``ShardWindowLoader`` (single steps for an MLP, ``context``-step windows for the GRU and the
Transformer, which see each window from a fresh state: truncated BPTT). The loss is the masked
mean squared error between the actor's mean and the label action; only the actor's parameters
are optimised (Adam), so the critic is left for the critic warm-up.

Every epoch: the mean train loss over the epoch, the validation loss over the held-out episodes
(split by episode), the metrics to forensics and the watchdogs, then an atomic checkpoint with
the validation loss as its metric. A watchdog halt (plateau, overfit ratio, a non-finite loss)
stops training and sets ``halted``; the pipeline's gate turns that into a failed stage, so
``learn`` never raises for it. A non-finite loss halts even without watchdogs (fail closed), and
its epoch is not checkpointed (``last`` stays the last good state). At the end the policy holds
the weights of the best epoch.

Resuming: if ``checkpoint_dir`` already holds a ``last`` checkpoint, ``learn`` restores the
network, the optimizer, the history and the epoch from it and continues with the next epoch.
Shuffling and torch's CPU generator are seeded by ``(seed, epoch)``, so a resumed run is
identical, bit for bit, to one that was never interrupted. The restored epochs are replayed into
``watchdogs`` (pass a fresh registry), so a plateau is detected at the same epoch either way.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from pydantic import Field
from torch import Tensor

from parallelcbf_core.algorithms.callbacks import Callback, training_callbacks
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.data.loader import ShardWindowLoader, WindowBatch
from parallelcbf_core.limits import MAX_BATCH, MAX_EPOCHS
from parallelcbf_core.ops.checkpoint import AtomicCheckpoint
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.seeding import derive_seed
from parallelcbf_core.settings import Settings

if TYPE_CHECKING:
    from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry

STAGE = "bc"


class BCConfig(Settings):
    """The settings of behaviour cloning (a campaign spec's ``stages.bc``; DAgger's retraining
    takes them too, with ``epochs`` replaced by its ``epochs_per_round``)."""

    epochs: int = Field(default=20, gt=0, le=MAX_EPOCHS,
                        description="passes over the training split (a resumed run stops at the "
                                    "same total)")
    batch_size: int = Field(default=256, gt=0, le=MAX_BATCH,
                            description="windows per batch (steps for the MLP, whose windows "
                                        "are single steps)")
    learning_rate: float = Field(default=3e-4, gt=0, description="Adam learning rate (constant)")
    weight_decay: float = Field(default=0.0, ge=0,
                                description="Adam weight decay (L2 on the actor's parameters)")
    val_fraction: float = Field(default=0.1, gt=0, lt=1,
                                description="fraction of the episodes held out for validation, "
                                            "split by a hash of (episode id, seed)")
    window_budget: int = Field(default=65536, gt=0, le=MAX_BATCH,
                               description="the most windows the loader's shuffle buffer holds")
    grad_clip: float = Field(default=1.0,
                             description="largest global gradient norm of the actor's "
                                         "parameters (<= 0: no clipping)")


def masked_mse(prediction: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean squared error over the real steps (``mask`` (B, T)) and every action dimension."""
    squared = torch.where(mask.unsqueeze(-1), (prediction - target) ** 2, 0.0)
    count = mask.sum() * prediction.shape[-1]
    return squared.sum() / count.clamp(min=1)



class BehaviorCloning:
    """Behaviour cloning of a ``PolicyAlgorithm`` on collected shards (see the module doc).

    Args:
        policy: the policy to train (its network is trained in place).
        config: the settings.
        checkpoint_dir: where the epoch checkpoints go; an existing ``last`` is resumed.
        watchdogs: the BC monitors (``DefaultWatchdogRegistry.from_preregistration(prereg, "bc",
            during_training=True)``), updated once per epoch.
        forensics: records every epoch's metrics (stage ``"bc"``).
        progress: called with every epoch's metrics.
        callbacks: more ``Callback``s, run after the watchdogs each epoch (``callbacks``: the
            one sequence every trainer runs: forensics, watchdogs, halt, checkpoint, progress).
        seed: seeds the split (``seed``) and each epoch's shuffle and torch's CPU generator
            (``derive_seed(seed, "epoch", k)``); the pipeline passes
            ``derive_seed(spec.seed, "bc")``.
    """

    def __init__(
        self,
        policy: PolicyAlgorithm,
        config: BCConfig,
        checkpoint_dir: str | Path,
        watchdogs: DefaultWatchdogRegistry | None = None,
        forensics: FailureForensics | None = None,
        progress: Callable[[dict[str, float]], None] | None = None,
        seed: int = 0,
        callbacks: Iterable[Callback] = (),
    ) -> None:
        self.policy = policy
        self.config = config
        self.seed = seed
        self.callbacks = training_callbacks(STAGE, forensics=forensics, watchdogs=watchdogs,
                                            progress=progress, callbacks=callbacks)
        self.network = policy.network
        self.optimizer = torch.optim.Adam(
            self.network.actor_parameters(),
            lr=config.learning_rate,
            weight_decay=config.weight_decay,
        )
        self.checkpoint = AtomicCheckpoint(checkpoint_dir, keep=2, mode="min")
        #: one row per epoch: epoch, bc/train_loss, bc/val_loss, bc/train_val_ratio,
        #: bc/samples_per_s, bc/lr
        self.history: list[dict[str, float]] = []
        self.halted = False
        self.halt_reason: str | None = None
        self.best_val_loss = math.inf
        self.best_epoch: int | None = None

    @property
    def epochs_run(self) -> int:
        """Epochs completed, those restored from a checkpoint included."""
        return len(self.history)

    @property
    def context(self) -> int:
        """Steps per training window: 1 for the MLP, the policy's ``context`` otherwise."""
        policy_config = self.network.config
        return 1 if policy_config.backbone == "mlp" else policy_config.context

    def learn(self, shard_paths: Sequence[str | Path]) -> BehaviorCloning:
        """Train on the accepted episodes of ``shard_paths`` (resuming from ``last``)."""
        cfg = self.config
        loaders = {
            split: ShardWindowLoader(
                shard_paths,
                context=self.context,
                batch_size=cfg.batch_size,
                split=split,
                val_fraction=cfg.val_fraction,
                seed=self.seed,
                accepted_only=True,
                window_budget=cfg.window_budget,
                shuffle=split == "train",
            )
            for split in ("train", "val")
        }
        train, val = loaders["train"], loaders["val"]
        policy_config = self.network.config
        if (train.obs_dim, train.action_dim) != (policy_config.obs_dim, policy_config.action_dim):
            raise ValueError(
                f"the shards have (obs_dim, action_dim) = {(train.obs_dim, train.action_dim)}, "
                f"the policy {(policy_config.obs_dim, policy_config.action_dim)}"
            )

        first_epoch = self._resume()
        for epoch in range(first_epoch, cfg.epochs + 1):
            if self.halted:
                break
            self._run_epoch(epoch, train, val)
        self._restore_best()
        self.network.train(False)
        return self

    def metrics(self) -> dict[str, float]:
        """The gate's inputs, at the best epoch (NaN if no epoch had a finite loss)."""
        row = next((r for r in self.history if r["epoch"] == self.best_epoch), None)
        if row is None:
            return {
                "bc/val_loss": math.nan,
                "bc/train_loss": math.nan,
                "bc/train_val_ratio": math.nan,
                "bc/epochs": float(self.epochs_run),
                "bc/best_epoch": math.nan,
            }
        return {
            "bc/val_loss": row["bc/val_loss"],
            "bc/train_loss": row["bc/train_loss"],
            "bc/train_val_ratio": row["bc/train_val_ratio"],
            "bc/epochs": float(self.epochs_run),
            "bc/best_epoch": float(row["epoch"]),
        }

    # ------------------------------------------------------------------ one epoch

    def _run_epoch(self, epoch: int, train: ShardWindowLoader, val: ShardWindowLoader) -> None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(derive_seed(self.seed, "epoch", epoch))
            train_loss, steps, seconds = self._train_epoch(epoch, train)
            val_loss = self._evaluate(val)
        ratio = val_loss / train_loss if train_loss > 0 else math.inf
        row: dict[str, float] = {
            "epoch": epoch,
            "bc/train_loss": train_loss,
            "bc/val_loss": val_loss,
            "bc/train_val_ratio": ratio,
            "bc/samples_per_s": steps / seconds if seconds > 0 else 0.0,
            "bc/lr": self.optimizer.param_groups[0]["lr"],
        }
        self.history.append(row)
        reason = self.callbacks.on_update(row, epoch)
        finite = math.isfinite(train_loss) and math.isfinite(val_loss)
        if reason is not None:
            self.halted, self.halt_reason = True, reason
        elif not finite:
            self.halted = True
            self.halt_reason = (
                f"bc loss is not finite at epoch {epoch} (train {train_loss}, val {val_loss})"
            )
        if finite:  # a halting epoch is saved too: a rerun stays halted (it resumes from it)
            self.checkpoint.save(self._checkpoint_state(epoch), step=epoch, metric=val_loss)
        self.callbacks.on_saved(row, epoch)

    def _train_epoch(self, epoch: int, loader: ShardWindowLoader) -> tuple[float, int, float]:
        """One pass over the train split -> (mean loss, steps trained, seconds).

        A non-finite batch loss ends the epoch before its update, with a NaN mean loss."""
        self.network.train(True)
        parameters = self.network.actor_parameters()
        loader.set_epoch(epoch)
        total, count = 0.0, 0
        started = time.perf_counter()
        for batch in loader:
            obs, action, mask, episode_start = self._to_device(batch)
            mean = self.network.actor_sequence(obs, episode_start)
            loss = masked_mse(mean, action, mask)
            if not bool(torch.isfinite(loss)):
                total = math.nan
                break
            self.optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            if self.config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(parameters, self.config.grad_clip)
            self.optimizer.step()
            steps = batch.num_steps
            total += float(loss.detach()) * steps
            count += steps
        seconds = time.perf_counter() - started
        mean_loss = total / count if count > 0 else math.nan
        return mean_loss, count, seconds

    @torch.no_grad()
    def _evaluate(self, loader: ShardWindowLoader) -> float:
        """Masked MSE over the whole validation split."""
        self.network.train(False)
        total, count = 0.0, 0
        for batch in loader:
            obs, action, mask, episode_start = self._to_device(batch)
            mean = self.network.actor_sequence(obs, episode_start)
            steps = batch.num_steps
            total += float(masked_mse(mean, action, mask)) * steps
            count += steps
        return total / count if count > 0 else math.nan

    def _to_device(self, batch: WindowBatch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        device = next(self.network.parameters()).device
        return (
            batch.obs.to(device),
            batch.action.to(device),
            batch.mask.to(device),
            batch.episode_start.to(device),
        )

    # ------------------------------------------------------------------ checkpoints

    def _resumable_config(self) -> dict[str, Any]:
        """What a resumed run must share with the run that wrote the checkpoint."""
        config = self.config.model_dump(mode="json", exclude={"epochs"})  # may train longer
        return {"bc": config, "seed": self.seed, "policy": self.policy.config()}

    def _checkpoint_state(self, epoch: int) -> dict[str, Any]:
        return {
            "policy": self.network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "epoch": epoch,
            "history": [dict(row) for row in self.history],
            "halted": self.halted,
            "halt_reason": self.halt_reason,
            "config": self._resumable_config(),
        }

    def _resume(self) -> int:
        """Restore from ``last`` if there is one; returns the first epoch still to run."""
        if self.checkpoint.last is None:
            return 1
        state = self.checkpoint.load("last")
        expected = self._resumable_config()
        if state.get("config") != expected:
            raise ValueError(
                f"{self.checkpoint.directory} holds a BC run with config {state.get('config')}, "
                f"not {expected}: resume with the same config or use a new checkpoint_dir"
            )
        self.network.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.history = [dict(row) for row in state["history"]]
        self.halted = bool(state["halted"])
        self.halt_reason = state["halt_reason"]
        reasons = [self.callbacks.on_restored(row, int(row["epoch"])) for row in self.history]
        reason = next((r for r in reversed(reasons) if r is not None), None)
        if reason is not None:
            self.halted, self.halt_reason = True, reason
        return int(state["epoch"]) + 1

    def _restore_best(self) -> None:
        """Load the best epoch's weights into the policy (if any epoch had a finite loss)."""
        best = self.checkpoint.best
        if best is None or best.metric is None:
            return
        self.network.load_state_dict(self.checkpoint.load("best")["policy"])
        self.best_epoch, self.best_val_loss = best.step, best.metric
