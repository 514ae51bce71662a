"""The base of every settings model: what the library's classes take and a campaign spec commits.

Each stage's settings (``BCConfig``, ``DAggerConfig``, ``CriticConfig``, ``PPOConfig``,
``Stage0Config``), the environment's (``envs.settings``) and the filter's
(``safety.config``) are defined once, where the class that uses them is defined, as a
``Settings`` subclass; the campaign spec (``ops.prereg``) is made of those same models, so a
setting has one definition, one bound and one default.

``Settings`` refuses what a typo would otherwise slip through: unknown fields, a bool or string
where a number belongs (strict), NaN and infinity; the upper bounds the fields use
(``limits.MAX_*``) keep a mistyped count from hanging the planner or asking for more memory than
a machine has.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError


class Settings(BaseModel):
    """Frozen, strict settings: unknown fields, non-numbers in numeric fields and NaN/inf are
    refused with the field named."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def settings_error(err: ValidationError, model: type[BaseModel] | None = None) -> ValueError:
    """A one-line ``ValueError`` naming every offending field (``Model.field`` with ``model``)
    and the value it got."""
    prefix = f"{model.__name__}." if model is not None else ""
    problems = []
    for e in err.errors():
        field = ".".join(str(p) for p in e["loc"])
        got = f" (got {e.get('input')!r})" if field else ""
        problems.append(f"{prefix}{field or '(top level)'}: {e['msg']}{got}")
    return ValueError("; ".join(problems))


def check_scene_weights(scenes: Mapping[str, float], what: str, known: tuple[str, ...]) -> None:
    """Scene weights name known scenes, are non-negative and are not all zero."""
    unknown = sorted(set(scenes) - set(known))
    if unknown:
        raise ValueError(f"{what}: unknown scene(s) {unknown}; expected some of {known}")
    if any(w < 0 for w in scenes.values()) or sum(scenes.values()) <= 0:
        raise ValueError(f"{what}: weights must be non-negative and not all zero")


def plain(settings: BaseModel) -> dict[str, Any]:
    """The settings as plain JSON values (what a run records and a task passes on)."""
    return settings.model_dump(mode="json")
