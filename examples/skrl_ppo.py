"""skrl's PPO on the filtered Toy2D vector env, through ``SkrlVecEnv`` (torch end to end).

Run: ``python examples/skrl_ppo.py --timesteps 20000``. The filter's intervention rate and
barrier minima are logged by skrl's trainer as ``Safety / ...`` (TensorBoard under
``--log-dir``); the last line gives the env's own count of collisions (always 0: the filter
holds whatever the policy does).
"""

from __future__ import annotations

import argparse

import torch
from skrl.agents.torch.ppo import PPO, PPO_CFG
from skrl.memories.torch import RandomMemory
from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
from skrl.trainers.torch import SequentialTrainer

from parallelcbf_core.adapters.skrl import SkrlVecEnv
from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper


class Policy(GaussianMixin, Model):
    def __init__(self, observation_space, action_space, device):
        Model.__init__(self, observation_space=observation_space, action_space=action_space,
                       device=device)
        GaussianMixin.__init__(self, clip_actions=True)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(self.num_observations, 64), torch.nn.Tanh(),
            torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, self.num_actions))
        self.log_std = torch.nn.Parameter(torch.zeros(self.num_actions))

    def compute(self, inputs, role=""):
        return self.net(inputs["observations"]), {"log_std": self.log_std}


class Value(DeterministicMixin, Model):
    def __init__(self, observation_space, action_space, device):
        Model.__init__(self, observation_space=observation_space, action_space=action_space,
                       device=device)
        DeterministicMixin.__init__(self)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(self.num_observations, 64), torch.nn.Tanh(),
            torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))

    def compute(self, inputs, role=""):
        return self.net(inputs["observations"]), {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=20_000, help="trainer steps (batches)")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--scene", default="single")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-dir", default="runs/skrl", help="skrl's experiment directory")
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    filtered = SafetyWrapper(Toy2DAvoidanceVecEnv(args.num_envs, scene=args.scene,
                                                  seed=args.seed), DualBarrierCBF())
    env = SkrlVecEnv(filtered)
    models = {"policy": Policy(env.observation_space, env.action_space, env.device),
              "value": Value(env.observation_space, env.action_space, env.device)}
    cfg = PPO_CFG(rollouts=16, learning_epochs=4, mini_batches=4, learning_rate=3e-4)
    cfg.experiment.directory = args.log_dir
    cfg.experiment.write_interval = 16
    cfg.experiment.checkpoint_interval = 0
    agent = PPO(models=models, memory=RandomMemory(memory_size=16, num_envs=env.num_envs,
                                                   device=env.device),
                observation_space=env.observation_space, action_space=env.action_space,
                device=env.device, cfg=cfg)
    SequentialTrainer(cfg={"timesteps": args.timesteps, "headless": True,
                           "disable_progressbar": True}, env=env, agents=agent).train()

    m = filtered.safety_metrics()
    print(f"episodes {int(m['episodes'])}, success {int(m['success'])}, "
          f"collisions {int(m['collision'])}, exits {int(m['out_of_arena'])}, "
          f"intervention rate {m['intervention_rate']:.3f}")


if __name__ == "__main__":
    main()
