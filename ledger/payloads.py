"""What each entry kind must carry, checked when an entry is appended.

The views read these fields by name, so a malformed payload would surface much later as a
NULL in someone's query; refusing it at ``append`` points at the caller that built it. Kinds
other than the ones below are free-form (any JSON object).
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Mapping
from typing import Any

from ledger.errors import LedgerInputError
from parallelcbf_core.data.integrity import canonical_json

ARTIFACT_KINDS = frozenset(
    {
        "prereg",
        "shard",
        # the shards of one collection as one artifact: its file lists their sha256s in plan
        # order, so its own sha256 is the dataset hash the flows and forensics name
        "dataset",
        "audit_report",
        "checkpoint",
        "forensics",
        "evaluation",
        "plot",
        "report",
    }
)
#: how a run can end (``run_finished``); a run without one shows as ``running`` in the runs view.
#: interrupted: stopped by SIGINT or SIGTERM (``parallelcbf run``), resumable by rerunning
RUN_STATUSES = ("completed", "halted", "failed", "interrupted")
#: how a gate's non-finite value is spelled in JSON (which has no NaN); DuckDB casts it back
NON_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}

_KIND = re.compile(r"[a-z][a-z0-9_]{0,63}")
_SHA256 = re.compile(r"[0-9a-f]{64}")


def is_sha256(value: object) -> bool:
    """A lowercase hex SHA-256 digest, as ``sha256_file`` returns it."""
    return isinstance(value, str) and _SHA256.fullmatch(value) is not None


def _text(v: object) -> bool:
    return isinstance(v, str) and bool(v)


def _count(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _number(v: object) -> bool:
    if isinstance(v, str):
        return v in NON_FINITE
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _shas(v: object) -> bool:
    return isinstance(v, list) and all(is_sha256(p) for p in v)


def _artifact_kind(v: object) -> bool:
    return isinstance(v, str) and v in ARTIFACT_KINDS


def _process(v: object) -> bool:
    """The writer process of a run (``ledger.liveness.this_process``)."""
    if not isinstance(v, dict) or not _text(v.get("host")):
        return False
    pid, ticks = v.get("pid"), v.get("start_ticks")
    texts = (v.get("boot_id"), v.get("pid_namespace"))
    return (_count(pid) and pid != 0 and (ticks is None or _count(ticks))
            and all(t is None or _text(t) for t in texts))


Field = tuple[str, Callable[[object], bool], str, bool]  # name, check, what it must be, required

_TEXT, _SHA, _COUNT = "a non-empty string", "a lowercase hex sha256", "an integer >= 0"
_SCHEMAS: dict[str, tuple[Field, ...]] = {
    "run_started": (
        ("run_id", _text, _TEXT, True),
        ("flow", _text, _TEXT, True),
        ("campaign", _text, _TEXT, False),
        ("prereg_sha256", is_sha256, _SHA, False),
        ("parameters", lambda v: isinstance(v, dict), "an object", True),
        ("code_version", _text, _TEXT, False),
        ("environment", lambda v: isinstance(v, dict), "an object", False),
        ("safety", lambda v: isinstance(v, dict), "an object", False),
        ("process", _process, "an object with a pid > 0 and a host",
         False),
    ),
    "run_finished": (
        ("run_id", _text, _TEXT, True),
        ("status", lambda v: v in RUN_STATUSES,
         "a final status (one of " + ", ".join(RUN_STATUSES) + ")", True),
    ),
    "artifact": (
        ("sha256", is_sha256, _SHA, True),
        ("kind", _artifact_kind, "one of " + ", ".join(sorted(ARTIFACT_KINDS)), True),
        ("path", _text, _TEXT, True),
        ("bytes", _count, _COUNT, True),
        ("rows", _count, _COUNT, False),
        ("run_id", _text, _TEXT, False),
        ("stage", _text, _TEXT, False),
        ("parents", _shas, "a list of sha256 digests", False),
        ("metadata", lambda v: isinstance(v, dict), "an object", False),
    ),
    "gate": (
        ("run_id", _text, _TEXT, True),
        ("stage", _text, _TEXT, True),
        ("metric", _text, _TEXT, True),
        ("value", _number, "a number", True),
        ("threshold", _number, "a number", False),
        ("passed", lambda v: isinstance(v, bool), "true or false", True),
        ("op", _text, _TEXT, False),
        ("message", lambda v: isinstance(v, str), "a string", False),
    ),
    "evaluation": (
        ("run_id", _text, _TEXT, True),
        ("stage", _text, _TEXT, True),
        ("scene", _text, _TEXT, True),
        *(
            (name, _count, _COUNT, True)
            for name in ("episodes", "success", "collision", "out_of_arena", "timeout")
        ),
    ),
}


def validate(kind: str, payload: Mapping[str, Any]) -> None:
    """Raise LedgerInputError naming the first field of ``payload`` that ``kind`` rejects."""
    if not isinstance(kind, str) or _KIND.fullmatch(kind) is None:
        raise LedgerInputError(
            f"entry kind {kind!r} must be lowercase letters, digits and '_' (at most 64)"
        )
    if not isinstance(payload, Mapping):
        raise LedgerInputError(f"{kind} payload must be a dict, got {type(payload).__name__}")
    for name, check, what, required in _SCHEMAS.get(kind, ()):
        value = payload.get(name)
        if value is None:
            if required:
                raise LedgerInputError(f"{kind} entry needs {name!r} ({what})")
        elif not check(value):
            if name == "kind":
                raise LedgerInputError(f"unknown artifact kind {value!r}: expected {what}")
            raise LedgerInputError(f"{kind} entry: {name!r} must be {what}, got {value!r}")


def encode(kind: str, payload: Mapping[str, Any]) -> str:
    """The payload's canonical JSON (what is stored and hashed)."""
    try:
        return canonical_json(payload)
    except (TypeError, ValueError) as exc:
        detail = "NaN or infinity is not JSON" if "Out of range" in str(exc) else str(exc)
        raise LedgerInputError(f"{kind} payload is not valid JSON: {detail}") from None


def as_number(kind: str, name: str, value: Any) -> float | str:
    """A float (numpy and torch scalars included) as JSON holds it: non-finite values by the
    names DuckDB casts back to DOUBLE."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise LedgerInputError(f"{kind} entry: {name!r} must be a number, got {value!r}") from None
    if math.isnan(number):
        return "NaN"
    if math.isinf(number):
        return "Infinity" if number > 0 else "-Infinity"
    return number


def as_count(kind: str, name: str, value: Any) -> int:
    """An integer count; floats are refused rather than truncated."""
    try:
        return operator.index(value)
    except TypeError:
        raise LedgerInputError(
            f"{kind} entry: {name!r} must be an integer, got {value!r}"
        ) from None
