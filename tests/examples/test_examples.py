"""The examples run as a user runs them (tiny sizes): CleanRL-style PPO, SB3 PPO through
SB3VecEnv and skrl PPO through SkrlVecEnv, each on the filtered env, each ending with 0
collisions; skrl's TensorBoard log holds the filter's record."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def run_example(name: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(REPO / "examples" / name), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.parametrize(
    ("name", "args"),
    [
        ("cleanrl_ppo.py", ["--total-timesteps", "2048", "--num-envs", "32", "--num-steps", "16"]),
        ("sb3_ppo.py", ["--timesteps", "2048", "--num-envs", "32", "--n-steps", "16"]),
    ],
)
def test_example_trains_without_a_collision(name: str, args: list[str]) -> None:
    last = run_example(name, *args).strip().splitlines()[-1]
    assert "collisions 0, exits 0" in last, last


def test_skrl_example_logs_the_filter_to_tensorboard(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = run_example("skrl_ppo.py", "--timesteps", "64", "--num-envs", "16",
                      "--log-dir", str(tmp_path))
    assert "collisions 0, exits 0" in out
    (events,) = tmp_path.glob("*/events.out.tfevents.*")
    tags = EventAccumulator(str(events)).Reload().Tags()["scalars"]
    assert {"Safety / intervention_rate", "Safety / h_hard_min"} <= set(tags), tags
