"""KL-anchored PPO (CleanRL-style, one file, read top to bottom).

Fine-tunes a ``PolicyAlgorithm`` (MLP, GRU or Transformer) with the safety filter in the loop,
while a KL penalty keeps it close to a frozen anchor (the BC/DAgger policy it started from):

    loss = clipped surrogate + vf_coef * value loss - ent_coef * entropy
           + beta * KL(pi || pi_anchor)

* Every iteration resets the env with a seed drawn from ``(seed, iteration)`` and collects
  ``rollout_steps`` steps of ``num_envs`` fresh episodes (``rollout.collect_rollout``); the
  action noise and the minibatch order come from a generator seeded the same way. Nothing
  random carries over between iterations, so a run resumed from its ``last`` checkpoint after
  iteration k does exactly what the uninterrupted run did from iteration k + 1 on. The price:
  no episode lasts longer than ``rollout_steps`` in training (longer ones are bootstrapped
  with the critic), so per-iteration success rates only count the episodes short enough to
  finish; the gate's success rate is therefore measured on complete episodes of the final
  policy (``eval_episodes``, see ``metrics``).
* Advantages: GAE(gamma, lambda), time-limit truncations bootstrapped from the final
  observation's value; normalised per minibatch.
* Minibatches: MLP policies sample single steps; recurrent ones (GRU, Transformer) take whole
  rollout sequences of a subset of envs and recompute them with ``forward_sequence`` from the
  envs' state at the rollout's start.
* The value loss is ``0.5 * (V - return)^2``, not clipped. The entropy is the Gaussian's
  closed form; the KL to the anchor is the closed form between the two diagonal Gaussians on the
  rollout's observations, with the anchor frozen (computed once per iteration, no grad).
* ``beta`` decays linearly from ``beta_start`` (iteration 0) to ``beta_end`` (the last
  iteration): ``beta_i = beta_start + (beta_end - beta_start) * i / (iterations - 1)``.
* After every iteration the metrics go to ``forensics`` and ``watchdogs`` (approx KL, clip
  fraction, collisions, all fail closed on NaN); a halt stops training with ``halted`` set and
  the reason in ``halt_reason`` (nothing is raised), and that iteration is not checkpointed.
  Otherwise the state is saved with ``AtomicCheckpoint(checkpoint_dir, keep=2, mode="max")``,
  the metric being the iteration's rollout success rate.

At the end the policy holds the final weights (those after the last update; after a halt, those
of the halted iteration). The checkpoint ``best`` holds, under ``"rollout_policy"``, the weights
that collected the rollout with the best success rate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import torch
from pydantic import Field, model_validator
from torch import Tensor

from parallelcbf_core.algorithms.callbacks import Callback, training_callbacks
from parallelcbf_core.algorithms.policies import (
    PolicyAlgorithm,
    select_state,
)
from parallelcbf_core.algorithms.rollout import (
    Rollout,
    collect_rollout,
    gae,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    recompute_means,
    reset_rollout_inputs,
    scene_split,
)
from parallelcbf_core.envs.factory import EnvFactory, toy2d_factory
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.limits import (
    MAX_BATCH,
    MAX_ENVS,
    MAX_EPISODES,
    MAX_EPOCHS,
    MAX_ITERATIONS,
    MAX_STEPS,
)
from parallelcbf_core.ops.checkpoint import AtomicCheckpoint
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.rollouts import filtered_env
from parallelcbf_core.safety import SafetyFilter
from parallelcbf_core.seeding import derive_seed
from parallelcbf_core.settings import Settings, check_scene_weights

if TYPE_CHECKING:
    from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry

#: history keys that measure wall-clock time (they differ between otherwise equal runs)
TIMING_KEYS = ("ppo/env_steps_per_s", "ppo/iteration_seconds")


class PPOConfig(Settings):
    """The settings of KL-anchored PPO (a campaign spec's ``stages.ppo``)."""

    iterations: int = Field(default=20, gt=0, le=MAX_ITERATIONS,
                            description="PPO iterations (rollout + update each)")
    num_envs: int = Field(default=256, gt=0, le=MAX_ENVS,
                          description="envs stepped side by side per rollout (N)")
    rollout_steps: int = Field(default=64, gt=0, le=MAX_STEPS,
                               description="steps per env per rollout (T); every rollout "
                                           "starts fresh episodes")
    update_epochs: int = Field(default=4, gt=0, le=MAX_EPOCHS, description="passes per rollout")
    num_minibatches: int = Field(default=4, gt=0, le=MAX_BATCH,
                                 description="minibatches per pass (over steps for the MLP, "
                                             "over env sequences for the GRU/Transformer)")
    learning_rate: float = Field(default=1e-4, gt=0, description="Adam learning rate (constant)")
    gamma: float = Field(default=0.99, ge=0, le=1, description="discount factor")
    gae_lambda: float = Field(default=0.95, ge=0, le=1, description="GAE lambda")
    clip_coef: float = Field(default=0.2, gt=0, description="PPO ratio clip range")
    vf_coef: float = Field(default=0.5, ge=0, description="weight of the value loss")
    ent_coef: float = Field(default=0.0, ge=0, description="weight of the entropy bonus")
    max_grad_norm: float = Field(default=0.5, gt=0,
                                 description="gradient-norm clip (actor and critic together)")
    beta_start: float = Field(default=1.0, ge=0, description="KL-to-anchor weight at iteration 0")
    beta_end: float = Field(default=0.1, ge=0,
                            description="KL-to-anchor weight at the last iteration (linear)")
    scenes: dict[str, float] = Field(default={"open": 0.5, "single": 0.5},
                                     description="scene weights of the rollout envs")
    eval_episodes: int = Field(default=256, ge=0, le=MAX_EPISODES,
                               description="complete episodes of the final policy for the "
                                           "success rate (0: the last rollout's), split over "
                                           "scenes by weight")
    eval_deterministic: bool = Field(default=True,
                                     description="the final evaluation acts with the mean")

    @model_validator(mode="after")
    def _check(self) -> PPOConfig:
        check_scene_weights(self.scenes, "scenes", SCENES)
        return self

    def beta(self, iteration: int) -> float:
        """The KL weight of ``iteration`` (linear from beta_start to beta_end)."""
        if self.iterations == 1:
            return self.beta_start
        frac = iteration / (self.iterations - 1)
        return self.beta_start + (self.beta_end - self.beta_start) * frac


def _resume_config(config: PPOConfig, seed: int) -> dict[str, Any]:
    """The settings a resumed run must share with the run that wrote the checkpoint: all but the
    final evaluation's (``iterations`` too: it sets the beta schedule)."""
    data = config.model_dump(mode="json", exclude={"eval_episodes", "eval_deterministic"})
    return {**data, "seed": seed}


class _EnvMajor:
    """The rollout as env-major (N, T, ...) tensors, the layout minibatches are cut from."""

    def __init__(self, rollout: Rollout, advantages: Tensor, returns: Tensor) -> None:
        def env_major(x: Tensor) -> Tensor:  # contiguous, so flattening (N, T) is a view
            return x.transpose(0, 1).contiguous()

        self.obs = env_major(rollout.obs)
        self.starts = env_major(rollout.episode_start)
        self.actions = env_major(rollout.actions)
        self.logprobs = env_major(rollout.logprobs)
        self.means = env_major(rollout.means)
        self.advantages = env_major(advantages)
        self.returns = env_major(returns)
        self.initial_state = rollout.initial_state


class KLAnchoredPPO:
    """PPO on ``policy`` with a KL penalty toward the frozen ``anchor``; see the module doc.

    Args:
        policy: the policy to train (its network is updated in place).
        anchor: the frozen reference policy (never updated; may have another backbone).
        config: the settings.
        checkpoint_dir: where ``AtomicCheckpoint`` keeps ``last``/``best``; a run resumes from
            ``last`` when one is there.
        watchdogs: per-iteration monitors (e.g. ``DefaultWatchdogRegistry.from_preregistration
            (spec, "ppo", during_training=True)``); None = unwatched.
        forensics: receives every iteration's metrics.
        make_env: ``(num_envs, scenes, seed) -> vector env``; wrapped in
            ``SafetyWrapper(env, safety_filter)``.
        progress: called with each iteration's metrics, after its checkpoint is saved (and
            for a halted iteration, which is not saved).
        safety_filter: the filter in the rollouts' and the final evaluation's loop (default
            ``DualBarrierCBF()``; a campaign passes its spec's, ``ops.safety_spec.build_filter``).
        callbacks: more ``Callback``s, run after the watchdogs each iteration (``callbacks``:
            forensics, watchdogs, halt, checkpoint, progress, the sequence every trainer runs).
        seed: iteration k's env reset, action noise and minibatch order are seeded with
            ``derive_seed(seed, "iteration", k)``, the final evaluation with
            ``derive_seed(seed, "evaluation")``; the pipeline passes
            ``derive_seed(spec.seed, "ppo")``.

    ``history`` holds one dict per iteration:

    * ``ppo/approx_kl``: ``E[(r - 1) - log r]`` of the updated policy against the rollout
      policy, over the whole rollout after the update (what the update did);
      ``ppo/minibatch_approx_kl`` is CleanRL's, the mean over minibatches before each step.
    * ``ppo/clip_fraction``: fraction of steps with ``|r - 1| > clip_coef``, over minibatches.
    * ``ppo/collisions``, ``ppo/out_of_arena``, ``ppo/episodes``: episodes of the rollout
      that ended so; ``ppo/success_rate``: successes over the rollout's finished episodes (0
      when none finished); ``ppo/return``: reward summed over the rollout, mean over envs.
    * ``ppo/kl_to_anchor``: mean KL(pi || anchor) of the rollout policy (before the update) on
      the rollout's observations, so 0 at iteration 0 when the policy starts as the anchor;
      ``ppo/kl_to_anchor_updated``: the same after the update.
    * ``ppo/beta``, ``ppo/policy_loss``, ``ppo/value_loss``, ``ppo/entropy``,
      ``ppo/kl_penalty`` (the KL term), ``ppo/grad_norm`` (before clipping): minibatch means.
    * ``ppo/intervention_rate``, ``ppo/fallback_rate``: filter interventions per env-step.
    * ``ppo/env_steps_per_s``: rollout env-steps per second (policy, filter and env);
      ``ppo/iteration_seconds``: the whole iteration (both in ``TIMING_KEYS``).
    """

    def __init__(
        self,
        policy: PolicyAlgorithm,
        anchor: PolicyAlgorithm,
        config: PPOConfig,
        checkpoint_dir: str | Path,
        watchdogs: DefaultWatchdogRegistry | None = None,
        forensics: FailureForensics | None = None,
        make_env: EnvFactory = toy2d_factory,
        progress: Callable[[dict[str, float]], None] | None = None,
        safety_filter: SafetyFilter | None = None,
        seed: int = 0,
        callbacks: Iterable[Callback] = (),
    ) -> None:
        if policy is anchor or policy.network is anchor.network:
            raise ValueError("the anchor must be a separate (frozen) copy of the policy")
        p, a = policy.network.config, anchor.network.config
        for name in ("obs_dim", "action_dim", "accel_limit"):
            if getattr(p, name) != getattr(a, name):
                raise ValueError(
                    f"policy and anchor differ in {name}: {getattr(p, name)} != {getattr(a, name)}"
                )
        self.policy = policy
        self.anchor = anchor
        self.config = config
        self.seed = seed
        self.callbacks = training_callbacks("ppo", forensics=forensics, watchdogs=watchdogs,
                                            progress=progress, callbacks=callbacks)
        self.make_env = make_env
        self.safety_filter = safety_filter
        self.network = policy.network
        self.optimizer = torch.optim.Adam(
            self.network.parameters(), lr=config.learning_rate, eps=1e-5
        )
        self.checkpoint = AtomicCheckpoint(checkpoint_dir, keep=2, mode="max")
        self.history: list[dict[str, float]] = []
        self.halted = False
        self.halt_reason: str | None = None
        #: outcomes of the final evaluation (None until ``learn`` ran it)
        self.evaluation: dict[str, float] | None = None
        #: the iteration of the checkpoint this run resumed from (None: started fresh)
        self.resumed_from: int | None = None
        self._rollout_policy: dict[str, Tensor] = {}

    # ------------------------------------------------------------------ training loop

    def learn(self) -> Self:
        """Run the remaining iterations (resuming from ``last``), then evaluate the result."""
        cfg = self.config
        first = self._resume()
        env = filtered_env(self.make_env, cfg.num_envs, cfg.scenes, self.seed,
                           self.safety_filter)
        try:
            for iteration in range(first, cfg.iterations):
                metrics = self._iteration(env, iteration)
                self.history.append(metrics)
                reason = self.callbacks.on_update(metrics, iteration)
                if reason is not None:
                    self.halted, self.halt_reason = True, reason
                else:  # a halting iteration is not saved: a rerun redoes it
                    success = metrics["ppo/success_rate"]
                    self.checkpoint.save(self._state(iteration), iteration, success)
                self.callbacks.on_saved(metrics, iteration)
                if self.halted:
                    break
        finally:
            env.close()
        if not self.halted and cfg.eval_episodes > 0:
            self.evaluation = self._evaluate()
        return self

    def _iteration(self, env: Any, iteration: int) -> dict[str, float]:
        """One rollout and one update; returns the iteration's metrics."""
        cfg, network = self.config, self.network
        began = time.perf_counter()
        seed = derive_seed(self.seed, "iteration", iteration)
        torch.manual_seed(seed)  # nothing should draw from it, but if anything does: reproducibly
        generator = torch.Generator().manual_seed(seed)  # minibatch order
        rollout_policy = {k: v.clone() for k, v in network.state_dict().items()}

        # 1. rollout: fresh episodes, the policy sampling, the filter in the loop
        obs, start, state = reset_rollout_inputs(network, env, seed)
        noise = torch.Generator(device=obs.device).manual_seed(seed)  # action noise
        rollout = collect_rollout(network, env, obs, start, state, cfg.rollout_steps, noise)
        advantages, returns = gae(rollout, cfg.gamma, cfg.gae_lambda)

        # 2. the frozen anchor on the same observations (every rollout starts at an episode
        #    start, so the anchor's initial state is its state there)
        env_major = _EnvMajor(rollout, advantages, returns)
        anchor_net = self.anchor.network
        anchor_mean, anchor_log_std = recompute_means(
            anchor_net, env_major.obs, env_major.starts, anchor_net.initial_state(rollout.num_envs)
        )
        kl_before = gaussian_kl(
            env_major.means, rollout.log_std, anchor_mean, anchor_log_std
        ).mean()

        # 3. the update
        beta = cfg.beta(iteration)
        stats = self._update(env_major, anchor_mean, anchor_log_std, beta, generator)

        # 4. where the update took the policy: approx KL to the rollout policy, KL to the anchor
        new_mean, new_log_std = recompute_means(
            network, env_major.obs, env_major.starts, rollout.initial_state
        )
        new_logprob = gaussian_log_prob(env_major.actions, new_mean, new_log_std)
        logratio = new_logprob - env_major.logprobs
        approx_kl = ((torch.exp(logratio) - 1.0) - logratio).mean()
        kl_after = gaussian_kl(new_mean, new_log_std, anchor_mean, anchor_log_std).mean()

        self._rollout_policy = rollout_policy
        return {
            "ppo/iteration": float(iteration),
            "ppo/approx_kl": float(approx_kl),
            "ppo/clip_fraction": stats["clip_fraction"],
            "ppo/minibatch_approx_kl": stats["minibatch_approx_kl"],
            "ppo/collisions": float(rollout.outcomes["collision"]),
            "ppo/success_rate": rollout.success_rate,
            "ppo/episodes": float(rollout.episodes),
            "ppo/out_of_arena": float(rollout.outcomes["out_of_arena"]),
            "ppo/return": float(rollout.rewards.sum(0).mean()),
            "ppo/kl_to_anchor": float(kl_before),
            "ppo/kl_to_anchor_updated": float(kl_after),
            "ppo/beta": beta,
            "ppo/value_loss": stats["value_loss"],
            "ppo/policy_loss": stats["policy_loss"],
            "ppo/entropy": stats["entropy"],
            "ppo/kl_penalty": stats["kl_penalty"],
            "ppo/grad_norm": stats["grad_norm"],
            "ppo/intervention_rate": rollout.intervention_rate,
            "ppo/fallback_rate": rollout.fallbacks / rollout.env_steps,
            "ppo/env_steps": float(rollout.env_steps),
            "ppo/env_steps_per_s": rollout.env_steps_per_s,
            "ppo/iteration_seconds": time.perf_counter() - began,
        }

    def _update(
        self,
        data: _EnvMajor,
        anchor_mean: Tensor,
        anchor_log_std: Tensor,
        beta: float,
        generator: torch.Generator,
    ) -> dict[str, float]:
        """``update_epochs`` passes of ``num_minibatches`` gradient steps over the rollout."""
        cfg, network = self.config, self.network
        recurrent = network.config.backbone != "mlp"
        num_envs, num_steps = data.obs.shape[0], data.obs.shape[1]
        units = num_envs if recurrent else num_envs * num_steps  # whole sequences or steps

        def take(x: Tensor, idx: Tensor) -> Tensor:
            """The minibatch's steps of an env-major (N, T, ...) tensor, flattened."""
            return x[idx].flatten(0, 1) if recurrent else x.flatten(0, 1)[idx]

        sums = dict.fromkeys(
            (
                "policy_loss",
                "value_loss",
                "entropy",
                "kl_penalty",
                "clip_fraction",
                "minibatch_approx_kl",
                "grad_norm",
            ),
            0.0,
        )
        count = 0
        for _epoch in range(cfg.update_epochs):
            order = torch.randperm(units, generator=generator)
            for idx in order.chunk(cfg.num_minibatches):
                if recurrent:
                    out = network.forward_sequence(
                        data.obs[idx], data.starts[idx], select_state(data.initial_state, idx)
                    )
                    mean, value = out.mean.flatten(0, 1), out.value.flatten(0, 1)
                else:
                    out = network.step(take(data.obs, idx), take(data.starts, idx), None)
                    mean, value = out.mean, out.value
                log_std = out.log_std

                new_logprob = gaussian_log_prob(take(data.actions, idx), mean, log_std)
                logratio = new_logprob - take(data.logprobs, idx)
                ratio = torch.exp(logratio)
                with torch.no_grad():  # before this minibatch's step (CleanRL's approx_kl)
                    minibatch_kl = ((ratio - 1.0) - logratio).mean()
                    clip_fraction = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()

                advantages = take(data.advantages, idx)
                if advantages.numel() > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

                # clipped surrogate (a loss: the negated objective)
                unclipped = -advantages * ratio
                clipped = -advantages * torch.clamp(ratio, 1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef)
                policy_loss = torch.max(unclipped, clipped).mean()
                # value regression to the lambda-returns (not clipped)
                value_loss = 0.5 * ((value - take(data.returns, idx)) ** 2).mean()
                # entropy of the Gaussian (state-independent std)
                entropy = gaussian_entropy(log_std)
                # KL(pi || anchor), closed form, anchor frozen
                kl_penalty = gaussian_kl(
                    mean, log_std, take(anchor_mean, idx), anchor_log_std
                ).mean()

                loss = (
                    policy_loss
                    + cfg.vf_coef * value_loss
                    - cfg.ent_coef * entropy
                    + beta * kl_penalty
                )
                self.optimizer.zero_grad(set_to_none=True)
                torch.autograd.backward(loss)
                grad_norm = torch.nn.utils.clip_grad_norm_(network.parameters(), cfg.max_grad_norm)
                self.optimizer.step()

                for key, value_t in (
                    ("policy_loss", policy_loss),
                    ("value_loss", value_loss),
                    ("entropy", entropy),
                    ("kl_penalty", kl_penalty),
                    ("clip_fraction", clip_fraction),
                    ("minibatch_approx_kl", minibatch_kl),
                    ("grad_norm", grad_norm),
                ):
                    sums[key] += float(value_t.detach())
                count += 1
        return {key: total / count for key, total in sums.items()}

    # ------------------------------------------------------------------ checkpoints

    def _state(self, iteration: int) -> dict[str, Any]:
        """Plain data: weights, optimizer, where we are, what happened so far."""
        return {
            "policy": self.policy.state_dict(),
            "rollout_policy": self._rollout_policy,
            "optimizer": self.optimizer.state_dict(),
            "iteration": iteration,
            "history": [dict(h) for h in self.history],
            "config": _resume_config(self.config, self.seed),
        }

    def _resume(self) -> int:
        """Load ``last`` when there is one; returns the first iteration still to run."""
        if self.checkpoint.last is None:
            return 0
        state = self.checkpoint.load("last")
        saved = state.get("config")
        if saved is not None and saved != _resume_config(self.config, self.seed):
            raise ValueError(
                f"{self.checkpoint.directory} holds a run with another configuration "
                f"({saved}); resume it with the same settings or use a new directory"
            )
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.history = [dict(h) for h in state["history"]]
        for iteration, row in enumerate(self.history):  # saved iterations never halted
            self.callbacks.on_restored(row, iteration)
        self.resumed_from = int(state["iteration"])
        return self.resumed_from + 1

    # ------------------------------------------------------------------ results

    def _evaluate(self) -> dict[str, float]:
        """Complete, filtered episodes of the final policy on fresh seeds (one per env)."""
        from parallelcbf_core.evaluation import evaluate_policy

        cfg = self.config
        episodes = scene_split(cfg.scenes, cfg.eval_episodes)
        outcomes = evaluate_policy(
            self.policy,
            episodes,
            seed=derive_seed(self.seed, "evaluation"),
            deterministic=cfg.eval_deterministic,
            safety_filter=self.safety_filter,
            make_env=self.make_env,
        )
        total = sum(o.episodes for o in outcomes.values())
        return {
            "episodes": float(total),
            "success": float(sum(o.success for o in outcomes.values())),
            "collision": float(sum(o.collision for o in outcomes.values())),
            "out_of_arena": float(sum(o.out_of_arena for o in outcomes.values())),
            "timeout": float(sum(o.timeout for o in outcomes.values())),
            "interventions": float(sum(o.interventions for o in outcomes.values())),
            "env_steps": float(sum(o.env_steps for o in outcomes.values())),
        }

    def metrics(self) -> dict[str, float]:
        """The gate's inputs.

        * ``ppo/success_rate``: success over the final evaluation's complete episodes of the
          final policy (``eval_episodes`` of them, deterministic unless configured otherwise);
          without an evaluation (``eval_episodes=0`` or a halted run), the last iteration's
          rollout success rate; NaN before any iteration.
        * ``ppo/collisions``: collisions over every iteration's rollout plus the evaluation.
        * ``ppo/kl_to_anchor``: KL(pi || anchor) of the final policy, on the last rollout.
        """
        last = self.history[-1] if self.history else {}
        collisions = sum(h["ppo/collisions"] for h in self.history)
        out = {
            "ppo/iterations": float(len(self.history)),
            "ppo/halted": float(self.halted),
            "ppo/kl_to_anchor": last.get("ppo/kl_to_anchor_updated", math.nan),
            "ppo/rollout_success_rate": last.get("ppo/success_rate", math.nan),
        }
        if self.evaluation is not None:
            ev = self.evaluation
            collisions += ev["collision"]
            out["ppo/success_rate"] = ev["success"] / max(ev["episodes"], 1.0)
            out["ppo/eval_episodes"] = ev["episodes"]
            out["ppo/eval_collisions"] = ev["collision"]
            out["ppo/eval_intervention_rate"] = ev["interventions"] / max(ev["env_steps"], 1.0)
        else:
            out["ppo/success_rate"] = out["ppo/rollout_success_rate"]
        out["ppo/collisions"] = float(collisions)
        return out
