"""Critic warmup: fit the value function of a frozen policy before PPO starts.

PPO's first updates are only as good as its advantages, and a value head that was never trained
(BC fits the actor only) makes them noise. ``warmup_critic`` rolls the policy out with the
safety filter in the loop (``rollout.collect_rollout``: fresh episodes every iteration, the env
and the action noise seeded from ``(seed, iteration)``), and regresses ``critic_parameters()``
onto GAE lambda-returns (time-limit truncations and the rollout's end bootstrapped with the
critic). The targets are recomputed with the current critic before every epoch (fitted
TD(lambda)): computed once from the untrained critic, a lambda-return is mostly that critic's
own guess, and two rounds of fitting to it left the explained variance below 0.4 where
refreshed targets reach about 0.78 (a BC-like MLP, 128 envs, open and single scenes).

The actor never moves: its parameters are excluded from the optimizer and from autograd for
the duration, and come out bit-identical.

Each iteration holds out a random ``holdout_fraction`` of its envs: they are never fitted, and
the explained variance reported is the fitted critic's on them (final iteration) against their
Monte Carlo returns, on the steps of episodes that ended inside the rollout. Not against
lambda-returns: with lambda = 0.95 most of a lambda-return's weight sits on the critic's own
bootstrapped values (``gamma (1 - lambda) / (1 - gamma lambda)``, about 0.83), so a critic
that merely stays smooth "explains" them. The only bootstrap left in the Monte Carlo target is
a time-limit truncation's, and that comes from the critic that collected the rollout, not the
one being measured (an untrained critic scored 0.55 against lambda-returns, above the smoke
gate's 0.5, and stays below 0.2 against Monte Carlo returns). No finished episode among the
held-out envs gives NaN (the gate fails closed).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
from pydantic import Field, model_validator
from torch import Tensor

from parallelcbf_core.algorithms.callbacks import Callback, training_callbacks
from parallelcbf_core.algorithms.policies import PolicyAlgorithm, PolicyNetwork, select_state
from parallelcbf_core.algorithms.rollout import (
    Rollout,
    collect_rollout,
    explained_variance,
    finished_mask,
    gae,
    recompute,
    reset_rollout_inputs,
)
from parallelcbf_core.envs.factory import EnvFactory, toy2d_factory
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.limits import MAX_BATCH, MAX_ENVS, MAX_EPOCHS, MAX_ITERATIONS, MAX_STEPS
from parallelcbf_core.rollouts import filtered_env
from parallelcbf_core.safety import SafetyFilter
from parallelcbf_core.seeding import derive_seed
from parallelcbf_core.settings import Settings, check_scene_weights


class CriticConfig(Settings):
    """The settings of the critic warmup (a campaign spec's ``stages.critic``)."""

    num_envs: int = Field(default=256, gt=0, le=MAX_ENVS,
                          description="envs stepped side by side per rollout (N)")
    rollout_steps: int = Field(default=200, gt=0, le=MAX_STEPS,
                               description="steps per env per rollout (T); every rollout "
                                           "starts fresh episodes")
    iterations: int = Field(default=2, gt=0, le=MAX_ITERATIONS,
                            description="rollout + fit rounds (later rounds bootstrap with the "
                                        "critic fitted before them)")
    epochs: int = Field(default=10, gt=0, le=MAX_EPOCHS,
                        description="passes over each rollout's training envs")
    batch_size: int = Field(default=1024, gt=0, le=MAX_BATCH,
                            description="steps per minibatch; recurrent backbones take whole "
                                        "env sequences, max(1, batch_size // rollout_steps)")
    learning_rate: float = Field(default=1e-3, gt=0, description="Adam learning rate")
    gamma: float = Field(default=0.99, ge=0, le=1, description="discount factor")
    gae_lambda: float = Field(default=0.95, ge=0, le=1,
                              description="GAE lambda of the value targets (1 = Monte Carlo, "
                                          "bootstrapped at truncations)")
    scenes: dict[str, float] = Field(default={"open": 0.5, "single": 0.5},
                                     description="scene weights of the rollout envs")
    holdout_fraction: float = Field(default=0.2, gt=0, lt=1,
                                    description="fraction of each rollout's envs never fitted, "
                                                "on which explained variance is measured")
    deterministic: bool = Field(default=False,
                                description="roll out the mean instead of sampling (PPO "
                                            "samples: keep False to fit the value of the "
                                            "policy PPO runs)")

    @model_validator(mode="after")
    def _check(self) -> CriticConfig:
        check_scene_weights(self.scenes, "scenes", SCENES)
        held = round(self.num_envs * self.holdout_fraction)
        if held < 1 or held >= self.num_envs:
            raise ValueError(
                f"num_envs={self.num_envs} with holdout_fraction={self.holdout_fraction} leaves "
                "no training or no held-out env"
            )
        return self


@dataclass
class CriticResult:
    """What the warmup measured."""

    #: explained variance of the final critic on the last iteration's held-out envs (Monte
    #: Carlo returns of their finished episodes)
    explained_variance: float
    #: mean training loss (MSE to the lambda-returns) of every epoch, in order
    value_loss: list[float]
    #: held-out explained variance after each iteration's fit
    explained_variances: list[float] = field(default_factory=list)
    #: held-out MSE of the final critic (same steps and targets)
    heldout_value_loss: float = math.nan
    #: env-steps collected
    env_steps: int = 0
    #: wall-clock seconds of the whole warmup
    seconds: float = 0.0
    #: why a callback ended the warmup early (None: every iteration ran)
    halt_reason: str | None = None

    def metrics(self) -> dict[str, float]:
        """The gate's inputs (``critic/explained_variance``) and the final training loss."""
        return {
            "critic/explained_variance": self.explained_variance,
            "critic/value_loss": self.value_loss[-1] if self.value_loss else math.nan,
            "critic/heldout_value_loss": self.heldout_value_loss,
        }


def _predict_values(network: PolicyNetwork, rollout: Rollout, envs: Tensor) -> Tensor:
    """No-grad critic values (len(envs), T) of the envs' whole rollout sequences."""
    _, _, values = recompute(
        network,
        rollout.obs[:, envs].transpose(0, 1),
        rollout.episode_start[:, envs].transpose(0, 1),
        select_state(rollout.initial_state, envs),
    )
    return values


def warmup_critic(
    policy: PolicyAlgorithm,
    config: CriticConfig,
    make_env: EnvFactory = toy2d_factory,
    progress: Callable[[dict[str, float]], None] | None = None,
    safety_filter: SafetyFilter | None = None,
    seed: int = 0,
    callbacks: Iterable[Callback] = (),
) -> CriticResult:
    """Fit ``policy``'s critic to returns of its own (frozen) actor; see the module doc.

    Args:
        policy: its critic parameters are trained in place; its actor is left untouched.
        config: the settings.
        make_env: ``(num_envs, scenes, seed) -> vector env``, wrapped in
            ``SafetyWrapper(env, safety_filter)``.
        progress: called after each iteration with its metrics.
        safety_filter: the filter in the rollouts' loop (default ``DualBarrierCBF()``; a
            campaign passes its spec's, ``ops.safety_spec.build_filter``).
        seed: iteration k's env reset, action noise, split and minibatch order are seeded
            with ``derive_seed(seed, "iteration", k)``; the pipeline passes
            ``derive_seed(spec.seed, "critic")``.
        callbacks: more ``Callback``s, given each iteration's metrics (``callbacks``); a reason
            one returns ends the warmup after that iteration (``CriticResult.halt_reason``).
    """
    cfg = config
    hooks = training_callbacks("critic", progress=progress, callbacks=callbacks)
    halt_reason: str | None = None
    network = policy.network
    recurrent = network.config.backbone != "mlp"
    actor = network.actor_parameters()
    critic = network.critic_parameters()
    optimizer = torch.optim.Adam(critic, lr=cfg.learning_rate)
    began = time.perf_counter()
    env = filtered_env(make_env, cfg.num_envs, cfg.scenes, seed, safety_filter)
    num_held = round(cfg.num_envs * cfg.holdout_fraction)
    losses: list[float] = []
    variances: list[float] = []
    heldout_loss = math.nan
    env_steps = 0
    flags = [p.requires_grad for p in actor]
    try:
        for p in actor:  # the actor is frozen: no graph, no gradient, no optimizer state
            p.requires_grad_(False)
        for iteration in range(cfg.iterations):
            round_seed = derive_seed(seed, "iteration", iteration)
            generator = torch.Generator().manual_seed(round_seed)  # split and minibatch order
            obs, start, state = reset_rollout_inputs(network, env, round_seed)
            noise = torch.Generator(device=obs.device).manual_seed(round_seed)  # action noise
            rollout = collect_rollout(
                network, env, obs, start, state, cfg.rollout_steps, noise, cfg.deterministic
            )
            env_steps += rollout.env_steps

            split = torch.randperm(cfg.num_envs, generator=generator)
            held, train = split[:num_held], split[num_held:]
            steps = cfg.rollout_steps
            obs_e = rollout.obs.transpose(0, 1).contiguous()  # env-major (N, T, ...)
            starts_e = rollout.episode_start.transpose(0, 1).contiguous()
            obs_flat, starts_flat = obs_e.flatten(0, 1), starts_e.flatten(0, 1)  # views
            everyone = torch.arange(cfg.num_envs)

            for _epoch in range(cfg.epochs):
                # targets: lambda-returns bootstrapped with the current critic (refreshed every
                # epoch, so the targets improve as the critic does: fitted TD(lambda))
                values = _predict_values(network, rollout, everyone).transpose(0, 1)
                _, returns = gae(rollout, cfg.gamma, cfg.gae_lambda, values)
                returns_e = returns.transpose(0, 1)
                if recurrent:  # whole sequences of a subset of the training envs
                    per_batch = max(1, cfg.batch_size // steps)
                    batches = train[torch.randperm(train.numel(), generator=generator)]
                    chunks = torch.split(batches, per_batch)
                else:  # single steps of the training envs (index = env * T + t)
                    flat = (train[:, None] * steps + torch.arange(steps)).flatten()
                    shuffled = flat[torch.randperm(flat.numel(), generator=generator)]
                    chunks = torch.split(shuffled, cfg.batch_size)
                total, count = 0.0, 0
                for idx in chunks:
                    if recurrent:
                        out = network.forward_sequence(
                            obs_e[idx], starts_e[idx], select_state(rollout.initial_state, idx)
                        )
                        value, target = out.value, returns_e[idx]
                    else:
                        out = network.step(obs_flat[idx], starts_flat[idx], None)
                        value, target = out.value, returns_e.flatten(0, 1)[idx]
                    loss = ((value - target) ** 2).mean()
                    optimizer.zero_grad(set_to_none=True)
                    torch.autograd.backward(loss)
                    optimizer.step()
                    total += float(loss.detach()) * idx.numel()
                    count += idx.numel()
                losses.append(total / count)

            # held out: Monte Carlo returns of the episodes that ended inside the rollout
            _, mc_returns = gae(rollout, cfg.gamma, 1.0)
            known = finished_mask(rollout)[:, held].transpose(0, 1)
            predicted = _predict_values(network, rollout, held)[known]
            target = mc_returns[:, held].transpose(0, 1)[known]
            variances.append(explained_variance(predicted, target))
            heldout_loss = float(((predicted - target) ** 2).mean()) if known.any() else math.nan
            metrics = {
                "critic/iteration": float(iteration),
                "critic/explained_variance": variances[-1],
                "critic/value_loss": losses[-1],
                "critic/heldout_value_loss": heldout_loss,
                "critic/env_steps_per_s": rollout.env_steps_per_s,
            }
            halt_reason = hooks.on_update(metrics, iteration)
            hooks.on_saved(metrics, iteration)  # nothing to save: the critic is in memory
            if halt_reason is not None:
                break
    finally:
        for p, flag in zip(actor, flags, strict=True):
            p.requires_grad_(flag)
        env.close()
    return CriticResult(
        explained_variance=variances[-1],
        value_loss=losses,
        explained_variances=variances,
        heldout_value_loss=heldout_loss,
        env_steps=env_steps,
        seconds=time.perf_counter() - began,
        halt_reason=halt_reason,
    )
