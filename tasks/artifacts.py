"""Publishing Prefect artifacts (markdown, tables) under stable keys.

Keys are stable across runs (``gate-audit``, ``yield-table``, ...) so the dashboard shows each
one's history. Outside a flow or task run (a plain function call in a test) there is no run to
attach to, and nothing is published.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.context import FlowRunContext, TaskRunContext

_KEY = re.compile(r"^[a-z0-9-]+$")


def _in_run() -> bool:
    return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def _check_key(key: str) -> str:
    if not _KEY.fullmatch(key):
        raise ValueError(f"artifact key {key!r} must match ^[a-z0-9-]+$ (Prefect's rule)")
    return key


def publish_markdown(key: str, markdown: str, description: str) -> None:
    """A markdown artifact under ``key`` (no-op outside a run)."""
    _check_key(key)
    if _in_run():
        create_markdown_artifact(key=key, markdown=markdown, description=description)


def _cell(value: Any) -> Any:
    if isinstance(value, float):
        return None if math.isnan(value) else round(value, 6)
    return value


def publish_table(key: str, rows: Sequence[Mapping[str, Any]], description: str) -> None:
    """A table artifact under ``key`` (no-op outside a run); NaN cells become empty."""
    _check_key(key)
    if _in_run():
        table = [{k: _cell(v) for k, v in row.items()} for row in rows]
        create_table_artifact(key=key, table=table, description=description)
