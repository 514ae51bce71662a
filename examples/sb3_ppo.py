"""Stable-Baselines3 PPO on the filtered Toy2D vector env, through ``SB3VecEnv``: one batched
step per ``VecEnv.step``, not a loop over single envs.

Run: ``python examples/sb3_ppo.py --timesteps 200000``. SB3's log shows ``rollout/...`` (from
``VecMonitor``) beside ``safety/intervention_rate``, ``safety/fallback_rate`` and the barrier
minima (``SafetyLogCallback``); the last line gives the env's own count of collisions.
"""

from __future__ import annotations

import argparse

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor

from parallelcbf_core.adapters.sb3 import SafetyLogCallback, SB3VecEnv
from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=200_000, help="env steps in all")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--n-steps", type=int, default=32, help="rollout length per env")
    parser.add_argument("--scene", default="single")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    filtered = SafetyWrapper(Toy2DAvoidanceVecEnv(args.num_envs, scene=args.scene,
                                                  seed=args.seed), DualBarrierCBF())
    env = VecMonitor(SB3VecEnv(filtered))
    model = PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=2048, n_epochs=4,
                seed=args.seed, verbose=1)
    model.learn(args.timesteps, callback=SafetyLogCallback())

    m = filtered.safety_metrics()
    print(f"episodes {int(m['episodes'])}, success {int(m['success'])}, "
          f"collisions {int(m['collision'])}, exits {int(m['out_of_arena'])}, "
          f"intervention rate {m['intervention_rate']:.3f}")


if __name__ == "__main__":
    main()
