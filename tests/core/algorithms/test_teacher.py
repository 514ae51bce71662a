"""ScriptedTeacher: goes around obstacles (no CBF deadlock), in the box, deterministic, saved."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from parallelcbf_core.algorithms import ScriptedTeacher, load
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv


class PlainGoalSeeking(ScriptedTeacher):
    """Straight at the goal, obstacles ignored: the deadlock the teacher exists to avoid."""

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        velocity, goal = observation[:, 2:4], observation[:, 4:6]
        return (2.0 * goal - 1.5 * velocity).clamp(-1.0, 1.0)


def test_teacher_goes_around_the_obstacle_where_goal_seeking_stalls() -> None:
    teacher = collect_episodes("single", 96, seed=5)
    plain = collect_episodes("single", 96, seed=5, teacher=PlainGoalSeeking())
    assert teacher.outcomes["collision"] == plain.outcomes["collision"] == 0
    assert teacher.accepted >= 0.97 * 96
    assert plain.outcomes["timeout"] >= 0.1 * 96  # the deadlock is real
    assert teacher.accepted > plain.accepted


@pytest.mark.parametrize("scene", ["open", "multi", "dynamic"])
def test_teacher_yields_on_every_scene(scene: str) -> None:
    result = collect_episodes(scene, 64, seed=11)
    assert result.accepted >= 0.85 * 64, result.outcomes
    if scene != "dynamic":
        assert result.outcomes["collision"] == 0 and result.outcomes["out_of_arena"] == 0


def test_actions_are_in_the_box_and_deterministic() -> None:
    env = Toy2DAvoidanceVecEnv(512, scene="multi", seed=0)
    obs, _ = env.reset(seed=0)
    teacher = ScriptedTeacher()
    scaled = obs * torch.linspace(0.1, 20.0, obs.shape[0]).unsqueeze(1)  # extreme states too
    for batch in (obs, scaled):
        action, state = teacher.predict(batch)
        assert state is None
        assert action.shape == (512, 2) and torch.isfinite(action).all()
        assert action.abs().max() <= teacher.settings.accel_limit
        assert torch.equal(action, teacher.act(batch))


def test_centre_line_tie_breaks_consistently() -> None:
    # robot at rest, obstacle dead ahead on the goal line: a definite side, not zero
    obs = torch.zeros(1, 42)
    obs[0, 4:6] = torch.tensor([2.0, 0.0])  # goal 2 m ahead
    obs[0, 6:8] = torch.tensor([0.6, 0.0])  # obstacle 0.6 m ahead on the line
    obs[0, 10], obs[0, 11] = 0.4, 1.0
    action = ScriptedTeacher().act(obs)
    assert action[0, 1].abs() > 0.1


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    teacher = ScriptedTeacher(cruise_speed=0.8)
    sha = teacher.save(tmp_path / "teacher.pt")
    assert len(sha) == 64
    loaded = load(tmp_path / "teacher.pt")
    assert isinstance(loaded, ScriptedTeacher) and loaded.settings == teacher.settings
    assert ScriptedTeacher.load(tmp_path / "teacher.pt").settings.cruise_speed == 0.8


def test_bad_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TypeError):
        ScriptedTeacher(gain=1.0)
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        ScriptedTeacher(dim=4)
    with pytest.raises(ValueError, match="observation must be"):
        ScriptedTeacher().act(torch.zeros(3, 41))
    with pytest.raises(FileNotFoundError, match="no saved algorithm"):
        load(tmp_path / "absent.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception, match=r"junk\.pt|pickle|load"):
        load(tmp_path / "junk.pt")
