"""``parallelcbf_core.device``: the spec's ``device`` setting resolved on this machine (CUDA's
presence is faked both ways, so every branch runs on a CPU-only machine too)."""

from __future__ import annotations

import pytest
import torch

from parallelcbf_core.device import DEVICE_SETTINGS, compute_device
from parallelcbf_core.envs.factory import environment, make_factory
from parallelcbf_core.envs.settings import DEVICE_TYPES, UAVSettings


@pytest.fixture(params=[False, True], ids=["no-cuda", "cuda"])
def cuda(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> bool:
    available: bool = request.param
    monkeypatch.setattr(torch.cuda, "is_available", lambda: available)
    return available


def test_cpu_is_the_cpu_whatever_the_machine(cuda: bool) -> None:
    assert compute_device("cpu") == torch.device("cpu")
    assert compute_device("cpu", DEVICE_TYPES["mujoco_uav"]) == torch.device("cpu")


def test_auto_is_cuda_where_available_and_the_simulator_steps_there(cuda: bool) -> None:
    assert compute_device("auto").type == ("cuda" if cuda else "cpu")
    assert compute_device("auto", DEVICE_TYPES["toy2d"]).type == ("cuda" if cuda else "cpu")
    # the quadrotor's physics are CPU-only: auto keeps its run on the CPU
    assert compute_device("auto", DEVICE_TYPES["mujoco_uav"]) == torch.device("cpu")


def test_cuda_without_cuda_is_refused_in_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError) as err:
        compute_device("cuda")
    assert str(err.value) == "device: cuda requested but torch.cuda.is_available() is False"


def test_cuda_is_cuda_where_available(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert compute_device("cuda") == torch.device("cuda")


def test_cuda_for_a_cpu_only_simulator_is_refused(cuda: bool) -> None:
    with pytest.raises(ValueError, match=r"^device: cuda requested but this simulator steps "
                                         r"on cpu only"):
        compute_device("cuda", DEVICE_TYPES["mujoco_uav"])


@pytest.mark.parametrize("bad", ["gpu", "CUDA", "cuda:0", ""])
def test_an_unknown_setting_is_refused_naming_the_field(bad: str) -> None:
    with pytest.raises(ValueError) as err:
        compute_device(bad)
    assert str(err.value) == f"device: expected one of {list(DEVICE_SETTINGS)}, got {bad!r}"


def test_the_env_factory_builds_on_the_device_it_is_given() -> None:
    info = environment("toy2d", "cpu")
    assert info is environment("toy2d")  # the CPU's is the cached one
    env = info.make(3, "single", 0)
    assert info.device == env.device == torch.device("cpu")
    obs, _ = env.reset(seed=0)
    assert obs.device.type == "cpu"
    with pytest.raises(ValueError, match=r"^device: the mujoco_uav simulator steps on cpu only"):
        make_factory(UAVSettings(name="mujoco_uav"), "cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_env_factory_builds_toy2d_on_cuda() -> None:
    info = environment("toy2d", "cuda")
    env = info.make(4, "multi", 0)
    obs, _ = env.reset(seed=0)
    assert info.device.type == env.device.type == obs.device.type == "cuda"
    assert environment("toy2d").device.type == "cpu"  # the cached CPU one is untouched
