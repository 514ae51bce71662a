"""PPO in one file, CleanRL style, on the filtered Toy2D vector env (torch end to end).

Every action the policy samples goes through ``DualBarrierCBF`` before the env executes it
(``SafetyWrapper``), so training explores freely and never collides. The loss is written out:
clipped policy surrogate, value loss, entropy bonus.

Run: ``python examples/cleanrl_ppo.py --total-timesteps 500000`` (about a minute on 2 cores).
Each update prints return, success and the filter's intervention rate; the last line gives
the env's own count of collisions.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn
from torch.distributions import Normal

from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper
from parallelcbf_core.types import TerminationReason


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--total-timesteps", type=int, default=500_000)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--num-steps", type=int, default=32, help="rollout length per env")
    p.add_argument("--scene", default="single")
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--update-epochs", type=int, default=4)
    p.add_argument("--num-minibatches", type=int, default=4)
    p.add_argument("--clip-coef", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args()


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.critic = nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64),
                                    nn.Tanh(), nn.Linear(64, 1))
        self.actor_mean = nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64),
                                        nn.Tanh(), nn.Linear(64, act_dim))
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def get_action_and_value(
        self, x: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        mean = self.actor_mean(x)
        dist = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(1), dist.entropy().sum(1), self.critic(x)


def main() -> None:
    args = parse_args()
    torch.manual_seed(args.seed)
    envs = SafetyWrapper(Toy2DAvoidanceVecEnv(args.num_envs, scene=args.scene, seed=args.seed),
                         DualBarrierCBF())
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    agent = Agent(obs_dim, act_dim)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    n, steps = args.num_envs, args.num_steps
    batch_size = n * steps
    minibatch_size = batch_size // args.num_minibatches
    obs = torch.zeros(steps, n, obs_dim)
    actions = torch.zeros(steps, n, act_dim)
    logprobs = torch.zeros(steps, n)
    rewards = torch.zeros(steps, n)
    dones = torch.zeros(steps, n)
    values = torch.zeros(steps, n)

    next_obs, _ = envs.reset(seed=args.seed)
    next_done = torch.zeros(n)
    start = time.perf_counter()
    num_updates = max(1, args.total_timesteps // batch_size)
    for update in range(1, num_updates + 1):
        returns_seen, successes, interventions = [], 0, 0.0
        for step in range(steps):  # rollout: the env autoresets in the same step
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            values[step], actions[step], logprobs[step] = value.flatten(), action, logprob
            next_obs, reward, terminated, truncated, info = envs.step(action)
            rewards[step] = reward
            next_done = (terminated | truncated).float()
            successes += int((info["termination_reason"] == TerminationReason.SUCCESS).sum())
            interventions += float(info["safety"]["intervened"].float().mean())
            returns_seen.append(float(reward.mean()))

        with torch.no_grad():  # generalised advantage estimation, bootstrapped
            next_value = agent.get_value(next_obs).flatten()
            advantages = torch.zeros_like(rewards)
            lastgaelam = torch.zeros(n)
            for t in reversed(range(steps)):
                nextnonterminal = 1.0 - (next_done if t == steps - 1 else dones[t + 1])
                nextvalues = next_value if t == steps - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
                advantages[t] = lastgaelam
            returns = advantages + values

        b_obs, b_actions = obs.reshape(-1, obs_dim), actions.reshape(-1, act_dim)
        b_logprobs, b_advantages = logprobs.reshape(-1), advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        for _ in range(args.update_epochs):
            for mb in torch.randperm(batch_size).split(minibatch_size):
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb],
                                                                              b_actions[mb])
                ratio = (newlogprob - b_logprobs[mb]).exp()
                adv = b_advantages[mb]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio,
                                    -adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef))
                v_loss = 0.5 * ((newvalue.flatten() - b_returns[mb]) ** 2).mean()
                loss = pg_loss.mean() - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()

        sps = int(update * batch_size / (time.perf_counter() - start))
        print(f"update {update}/{num_updates}: mean reward {sum(returns_seen) / steps:+.4f}, "
              f"successes {successes}, intervention rate {interventions / steps:.3f}, "
              f"SPS {sps}", flush=True)

    m = envs.safety_metrics()
    print(f"episodes {int(m['episodes'])}, success {int(m['success'])}, "
          f"collisions {int(m['collision'])}, exits {int(m['out_of_arena'])}, "
          f"intervention rate {m['intervention_rate']:.3f}")


if __name__ == "__main__":
    main()
