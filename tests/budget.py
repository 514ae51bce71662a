"""How many examples a property test runs: the budget of the run it is part of.

``make test`` runs each property test's own count; ``CI=1`` four times as many;
``make test-fast`` (``PARALLELCBF_TEST_FAST=1``) a quarter, at least 3, so that the inner loop
still draws from every strategy."""

from __future__ import annotations

import os

#: set by ``make test-fast``
FAST = os.environ.get("PARALLELCBF_TEST_FAST", "") not in ("", "0")
SCALE = 4.0 if os.environ.get("CI") else 0.25 if FAST else 1.0


def examples(count: int) -> int:
    """``count`` examples scaled to this run's budget."""
    return max(3, round(count * SCALE))
