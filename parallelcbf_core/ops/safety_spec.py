"""The campaign spec's ``safety`` section: which filter a campaign runs with, and every setting.

The section is a discriminated union on ``filter``. Each branch is the filter's own settings
model (``parallelcbf_core.safety.config``) with the ``filter`` name added, so every setting
keeps its one definition, bound and default there; nothing here repeats a field::

    safety:
      filter: DualBarrierCBF
      gamma: 0.25
      dodge_steps: 20
      ...

    safety:
      filter: ChanceConstrainedDualBarrierCBF
      gamma: 0.25
      ...
      delta: 0.01     # the noise model: ChanceConstrainedSettings' own fields
      sigma: 0.02

``build_filter(spec.safety)`` is the one place a pipeline turns the section into a filter;
``filter_settings`` gives the settings object it is built from. ``settings.plain(section)`` is
the section as plain JSON (what a task takes across processes and the ledger records) and
``safety_section`` validates it back. Settings the YAML leaves out
take the settings model's defaults, and the committed canonical JSON holds every one of them
(``model_dump``), so the hash commits the values that ran.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, TypeAdapter, ValidationError

from parallelcbf_core.safety import ChanceConstrainedDualBarrierCBF, DualBarrierCBF, SafetyFilter
from parallelcbf_core.safety.config import ChanceConstrainedSettings, DualBarrierSettings


class DualBarrierSpec(DualBarrierSettings):
    """``safety`` for ``DualBarrierCBF``: its settings (``DualBarrierSettings``) and its name."""

    filter: Literal["DualBarrierCBF"] = Field(description="the filter class")


class ChanceConstrainedSpec(ChanceConstrainedSettings):
    """``safety`` for ``ChanceConstrainedDualBarrierCBF``: its settings
    (``ChanceConstrainedSettings``: ``DualBarrierCBF``'s and the noise model's) and its name."""

    filter: Literal["ChanceConstrainedDualBarrierCBF"] = Field(description="the filter class")


#: a validated ``safety`` section (one of the branches)
SafetySection = DualBarrierSpec | ChanceConstrainedSpec
#: the spec's ``safety`` field: one branch per filter class, chosen by ``filter``
SafetySpec = Annotated[SafetySection, Field(discriminator="filter")]

#: filter name -> the filter class it builds (its ``settings_model`` is the branch's base)
FILTERS: dict[str, type[DualBarrierCBF]] = {
    "DualBarrierCBF": DualBarrierCBF,
    "ChanceConstrainedDualBarrierCBF": ChanceConstrainedDualBarrierCBF,
}

#: the hint a spec without a ``safety`` section gets
EXAMPLE = "`safety: {filter: DualBarrierCBF}`"


def _filter_class(section: SafetySection) -> type[DualBarrierCBF]:
    cls = FILTERS.get(section.filter)
    if cls is None:
        raise ValueError(f"safety.filter: unknown filter {section.filter!r}; expected one of "
                         f"{', '.join(map(repr, FILTERS))}")
    return cls


def filter_settings(section: SafetySection) -> DualBarrierSettings:
    """The section as its filter's own settings model (the ``filter`` name dropped)."""
    settings: DualBarrierSettings = _filter_class(section).settings_model(
        **section.model_dump(exclude={"filter"}))
    return settings


def build_filter(section: SafetySection) -> SafetyFilter:
    """The filter the spec's ``safety`` section names, with exactly its settings."""
    return _filter_class(section)(filter_settings(section))


_ADAPTER: TypeAdapter[SafetySection] = TypeAdapter(SafetySpec)


def safety_section(data: Mapping[str, Any] | SafetySection) -> SafetySection:
    """A ``safety`` section from its plain form (``settings.plain``, e.g. a task's input that
    crossed a process boundary); ``ValueError`` naming the setting when it is not valid."""
    plain = data.model_dump() if isinstance(data, BaseModel) else dict(data)
    try:
        return _ADAPTER.validate_python(plain)
    except ValidationError as err:
        problems = "; ".join(
            ": ".join(describe_error(("safety", *e["loc"]), e["type"], e["msg"], e.get("ctx"))
                      or ("safety", e["msg"]))
            for e in err.errors()
        )
        raise ValueError(problems) from None


def describe_error(loc: tuple[Any, ...], kind: str, message: str,
                   ctx: Mapping[str, Any] | None) -> tuple[str, str] | None:
    """``(field, message)`` for a validation error inside ``safety`` (the union's tag taken out
    of the location), or None for errors elsewhere."""
    if not loc or loc[0] != "safety":
        return None
    names = ", ".join(map(repr, FILTERS))
    if len(loc) == 1:
        if kind == "missing":
            return "safety", f"missing; add a safety section, e.g. {EXAMPLE}"
        if kind == "union_tag_not_found":
            return "safety.filter", f"missing; name the filter, one of {names}"
        if kind == "union_tag_invalid":
            tag = (ctx or {}).get("tag")
            return "safety.filter", f"unknown filter {tag!r}; expected one of {names}"
        if kind == "model_attributes_type":
            return "safety", f"expected a mapping, e.g. {EXAMPLE}"
    rest = loc[2:] if len(loc) > 1 and loc[1] in FILTERS else loc[1:]
    return ".".join(str(p) for p in ("safety", *rest)), message
