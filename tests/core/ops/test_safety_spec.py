"""The spec's ``safety`` section: validation through ``PreRegistration``, and the filter it
builds (``build_filter``), whose settings are exactly the section's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from parallelcbf_core.ops.prereg import PreRegistration, SpecError
from parallelcbf_core.ops.safety_spec import (
    ChanceConstrainedSpec,
    DualBarrierSpec,
    build_filter,
    filter_settings,
    safety_section,
)
from parallelcbf_core.safety import ChanceConstrainedDualBarrierCBF, DualBarrierCBF
from parallelcbf_core.safety.config import ChanceConstrainedSettings, DualBarrierSettings
from parallelcbf_core.settings import plain

CAMPAIGNS = Path(__file__).resolve().parents[3] / "campaigns"


def _smoke_dict() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text())
    return data


def _spec(**safety: Any) -> PreRegistration:
    data = _smoke_dict()
    data["safety"] = safety
    return PreRegistration.from_mapping(data)


def _error(data: dict[str, Any]) -> str:
    with pytest.raises(SpecError) as info:
        PreRegistration.from_mapping(data, source="spec.yaml")
    message = str(info.value)
    assert "\n" not in message  # one line
    return message


@pytest.mark.parametrize("campaign", sorted(p.name for p in CAMPAIGNS.glob("*.yaml")))
def test_every_campaign_writes_its_filter_settings_out(campaign: str) -> None:
    raw = yaml.safe_load((CAMPAIGNS / campaign).read_text())["safety"]
    spec = PreRegistration.from_yaml(CAMPAIGNS / campaign)
    assert raw["filter"] == spec.safety.filter == "DualBarrierCBF"
    # every setting of the filter's own model is written out, none implied by a default
    assert set(raw) == set(type(spec.safety).model_fields)
    assert plain(spec.safety) == raw


@pytest.mark.parametrize(("branch", "settings"), [(DualBarrierSpec, DualBarrierSettings),
                                                  (ChanceConstrainedSpec,
                                                   ChanceConstrainedSettings)])
def test_each_branch_is_the_settings_model_plus_the_filter_name(
    branch: type[DualBarrierSettings], settings: type[DualBarrierSettings]
) -> None:
    # one definition of every setting: the section adds the name and nothing else
    assert issubclass(branch, settings)
    assert set(branch.model_fields) == set(settings.model_fields) | {"filter"}
    for name, field in settings.model_fields.items():
        assert branch.model_fields[name].default == field.default


def test_a_spec_without_safety_says_what_to_add() -> None:
    data = _smoke_dict()
    del data["safety"]
    assert _error(data) == ("spec.yaml: invalid campaign spec: safety: missing; add a safety "
                            "section, e.g. `safety: {filter: DualBarrierCBF}`")


@pytest.mark.parametrize(
    ("safety", "message"),
    [
        ({"filter": "ControlBarrier"},
         "safety.filter: unknown filter 'ControlBarrier'; expected one of 'DualBarrierCBF', "
         "'ChanceConstrainedDualBarrierCBF'"),
        ({"gamma": 0.3}, "safety.filter: missing; name the filter"),
        ({"filter": "DualBarrierCBF", "gamma": 0.0}, "safety.gamma: Input should be greater"),
        ({"filter": "DualBarrierCBF", "gamma": 1.5}, "safety.gamma: Input should be less"),
        ({"filter": "DualBarrierCBF", "gamma": "fast"}, "safety.gamma: Input should be a valid"),
        ({"filter": "DualBarrierCBF", "dodge_steps": 0}, "safety.dodge_steps: Input should be"),
        ({"filter": "DualBarrierCBF", "backend": "cvxpy"}, "safety.backend: Input should be"),
        ({"filter": "DualBarrierCBF", "gama": 0.3},
         "safety.gama: Extra inputs are not permitted"),
        ("DualBarrierCBF", "safety: expected a mapping, e.g. `safety: {filter: DualBarrierCBF}`"),
        # the noise model belongs to the chance-constrained filter only
        ({"filter": "DualBarrierCBF", "sigma": 0.1},
         "safety.sigma: Extra inputs are not permitted"),
        ({"filter": "ChanceConstrainedDualBarrierCBF", "delta": 0.7},
         "safety.delta: Input should be less than 0.5"),
        ({"filter": "ChanceConstrainedDualBarrierCBF", "sigma": -0.1},
         "safety.sigma: Input should be greater than or equal to 0"),
        ({"filter": "ChanceConstrainedDualBarrierCBF", "bound": "chebyshev"},
         "safety.bound: Input should be"),
    ],
)
def test_invalid_safety_sections_name_the_field(safety: Any, message: str) -> None:
    data = _smoke_dict()
    data["safety"] = safety
    assert message in _error(data)


def test_the_built_filter_has_the_specs_settings() -> None:
    spec = _spec(filter="DualBarrierCBF", gamma=0.1, dodge_steps=5, horizon=60, refinements=1,
                 native=False, moving_obstacles="relative")
    shield = build_filter(spec.safety)
    assert type(shield) is DualBarrierCBF
    assert isinstance(shield, DualBarrierCBF)  # for mypy
    expected = DualBarrierSettings(gamma=0.1, dodge_steps=5, horizon=60, refinements=1,
                                   native=False, moving_obstacles="relative")
    assert shield.settings == expected == filter_settings(spec.safety)
    assert type(shield.settings) is DualBarrierSettings  # the library's model, no spec name
    assert (shield.gamma, shield.dodge_steps, shield.horizon) == (0.1, 5, 60)
    # a fresh filter per call: a filter is never shared between stages or threads
    assert build_filter(spec.safety) is not shield


def test_implied_settings_are_the_models_defaults_and_are_committed() -> None:
    short = _spec(filter="DualBarrierCBF")
    assert filter_settings(short.safety) == DualBarrierSettings()
    committed = PreRegistration.model_validate_json(short.canonical_json())
    assert plain(committed.safety) == DualBarrierSpec(filter="DualBarrierCBF").model_dump()
    assert short.sha256() == PreRegistration.from_yaml(CAMPAIGNS / "smoke.yaml").sha256()
    assert _spec(filter="DualBarrierCBF", gamma=0.2).sha256() != short.sha256()


def test_the_plain_record_round_trips_and_is_checked() -> None:
    section = _spec(filter="DualBarrierCBF", gamma=0.4).safety
    record = plain(section)
    assert record["filter"] == "DualBarrierCBF" and record["gamma"] == 0.4
    assert safety_section(record) == section
    with pytest.raises(ValueError, match=r"^safety\.refinements: Input should be"):
        safety_section({**record, "refinements": -1})
    with pytest.raises(ValueError, match=r"safety\.filter: unknown filter 'Nope'"):
        safety_section({**record, "filter": "Nope"})


def test_the_chance_constrained_branch_builds_the_chance_filter() -> None:
    spec = _spec(filter="ChanceConstrainedDualBarrierCBF", gamma=0.3, dodge_steps=8,
                 delta=0.05, sigma=0.02, sigma_velocity=0.1, bound="gaussian")
    assert isinstance(spec.safety, ChanceConstrainedSpec)
    shield = build_filter(spec.safety)
    assert type(shield) is ChanceConstrainedDualBarrierCBF
    assert isinstance(shield, ChanceConstrainedDualBarrierCBF)  # for mypy
    expected = ChanceConstrainedSettings(gamma=0.3, dodge_steps=8, delta=0.05, sigma=0.02,
                                         sigma_velocity=0.1, bound="gaussian")
    assert shield.settings == expected
    assert type(shield.settings) is ChanceConstrainedSettings
    record = plain(spec.safety)
    assert record["filter"] == "ChanceConstrainedDualBarrierCBF" and record["delta"] == 0.05
    assert safety_section(record) == spec.safety
    # the committed JSON round-trips to the same branch
    assert PreRegistration.model_validate_json(spec.canonical_json()).safety == spec.safety
