"""The spec's ``substitution`` section: validation with one line naming the field, each
backbone's network, and the hash (covers the section; unchanged for specs without one)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from parallelcbf_core.algorithms.policies import BACKBONES
from parallelcbf_core.ops.prereg import PreRegistration, SpecError

CAMPAIGNS = Path(__file__).resolve().parents[3] / "campaigns"


def _smoke() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text())
    return data


def _with(substitution: Any) -> dict[str, Any]:
    data = _smoke()
    data["substitution"] = substitution
    return data


@pytest.mark.parametrize(
    ("substitution", "field", "words"),
    [
        ({"backbones": ["gru", "lstm"]}, "substitution.backbones", "unknown backbone(s) ['lstm']"),
        ({"backbones": ["gru", "mlp", "gru"]}, "substitution.backbones",
         "['gru'] listed more than once"),
        ({"backbones": []}, "substitution.backbones", "at least 1 item"),
        ({"backbones": "gru"}, "substitution.backbones", "valid tuple"),
        ({}, "substitution.backbones", "Field required"),
        ({"backbones": ["gru"], "policies": {"mlp": {"hidden_sizes": [8]}}},
         "substitution.policies", "override(s) for ['mlp'], which backbones does not list"),
        ({"backbones": ["gru"], "policies": {"gru": {"hiden_size": 8}}},
         "substitution.policies", "gru: unknown policy field(s) ['hiden_size']"),
        ({"backbones": ["gru"], "policies": {"gru": {"backbone": "mlp"}}},
         "substitution.policies", "unknown policy field(s) ['backbone']"),
        ({"backbones": ["transformer"], "policies": {"transformer": {"d_model": 30}}},
         "substitution.policies.transformer", "d_model (30) must be divisible by num_heads (4)"),
        ({"backbones": ["gru"], "policies": {"gru": {"hidden_size": 0}}},
         "substitution.policies.gru", "hidden_size: Input should be greater than 0"),
        ({"backbones": ["gru"], "typo": 1}, "substitution.typo", "Extra inputs"),
    ],
)
def test_bad_substitutions_are_refused_in_one_line_naming_the_field(
    substitution: Any, field: str, words: str
) -> None:
    with pytest.raises(SpecError) as caught:
        PreRegistration.from_mapping(_with(substitution), source="sub.yaml")
    message = str(caught.value)
    assert "\n" not in message
    assert f"sub.yaml: invalid campaign spec: {field}: " in message, message
    assert words in message, message


def test_each_backbone_is_the_policy_section_with_its_overrides() -> None:
    spec = PreRegistration.from_mapping(_with({
        "backbones": ["gru", "transformer", "mlp"],
        "policies": {"transformer": {"d_model": 32, "num_layers": 2}},
    }))
    assert spec.substitution is not None
    assert spec.substitution.backbones == ("gru", "transformer", "mlp")
    gru, transformer, mlp = (spec.backbone_policy(b) for b in spec.substitution.backbones)
    assert (gru.backbone, gru.hidden_size, gru.num_layers) == ("gru", 64, 2)  # smoke's policy
    assert (transformer.backbone, transformer.d_model, transformer.num_layers) == \
        ("transformer", 32, 2)
    assert (transformer.num_heads, transformer.context) == (4, 16)  # not overridden: policy's
    assert (mlp.backbone, mlp.hidden_sizes) == ("mlp", (128, 128))
    with pytest.raises(ValueError, match=r"substitution.backbones: 'lstm' is not listed"):
        spec.backbone_policy("lstm")


def test_the_backbones_come_from_the_library_not_a_copy() -> None:
    every = list(BACKBONES)
    spec = PreRegistration.from_mapping(_with({"backbones": every}))
    assert spec.substitution is not None and list(spec.substitution.backbones) == every


def test_the_hash_covers_the_substitution_and_leaves_other_specs_alone() -> None:
    plain = PreRegistration.from_mapping(_smoke())
    assert "substitution" not in plain.canonical_json()  # the hash every spec had before
    assert PreRegistration.from_mapping(_with(None)).sha256() == plain.sha256()
    one = PreRegistration.from_mapping(_with({"backbones": ["mlp", "gru"]}))
    order = PreRegistration.from_mapping(_with({"backbones": ["gru", "mlp"]}))
    sized = PreRegistration.from_mapping(_with({"backbones": ["mlp", "gru"],
                                                "policies": {"gru": {"hidden_size": 32}}}))
    assert len({plain.sha256(), one.sha256(), order.sha256(), sized.sha256()}) == 4
    changed = sized.changes(one)
    assert changed == ["substitution.policies.gru: None -> {'hidden_size': 32}"]


def test_a_committed_substitution_spec_verifies(tmp_path: Path) -> None:
    spec = PreRegistration.from_yaml(CAMPAIGNS / "substitution.yaml")
    sha = spec.commit_to_artifact(tmp_path / "committed.json")
    assert PreRegistration.verify(tmp_path / "committed.json", sha).substitution == \
        spec.substitution


@pytest.mark.parametrize("name", ["substitution.yaml", "substitution-paper.yaml"])
def test_the_shipped_substitution_campaigns_validate(name: str) -> None:
    spec = PreRegistration.from_yaml(CAMPAIGNS / name)
    assert spec.substitution is not None and len(spec.substitution.backbones) >= 2
    for backbone in spec.substitution.backbones:
        assert spec.backbone_policy(backbone).backbone == backbone


def test_the_paper_campaign_has_the_papers_sizes() -> None:
    spec = PreRegistration.from_yaml(CAMPAIGNS / "substitution-paper.yaml")
    gru, transformer = spec.backbone_policy("gru"), spec.backbone_policy("transformer")
    assert (gru.hidden_size, gru.num_layers) == (128, 1)
    assert (transformer.d_model, transformer.num_layers, transformer.num_heads,
            transformer.context) == (256, 4, 8, 64)
    assert spec.stages.bc.epochs == 50


def test_the_mapping_is_not_mutated() -> None:
    data = _with({"backbones": ["gru"], "policies": {"gru": {"hidden_size": 8}}})
    before = copy.deepcopy(data)
    PreRegistration.from_mapping(data)
    assert data == before
