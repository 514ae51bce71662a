"""Layer 4, operations: pre-registration, watchdogs, forensics, atomic checkpoints and the
dataset audit. Everything here is plain Python over files; orchestration lives in ``flows``.

Importing the package imports none of its modules: each name loads its module on first use
(PEP 562), so ``algorithms`` can use ``ops.checkpoint`` while ``ops.prereg`` is built from the
algorithms' settings models without an import cycle."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from parallelcbf_core.ops.audit import (
        CHECK_NAMES,
        AuditReport,
        CheckResult,
        DatasetAudit,
        ShardSummary,
    )
    from parallelcbf_core.ops.checkpoint import (
        AtomicCheckpoint,
        CheckpointError,
        CheckpointInfo,
        CheckpointNotFoundError,
    )
    from parallelcbf_core.ops.forensics import FailureForensics, ForensicsDump
    from parallelcbf_core.ops.prereg import (
        STAGES,
        AuditThresholds,
        CriteriaReport,
        Criterion,
        CriterionResult,
        PreRegistration,
        SpecError,
        SpecMismatchError,
    )
    from parallelcbf_core.ops.safety_spec import (
        ChanceConstrainedSpec,
        DualBarrierSpec,
        SafetySpec,
        build_filter,
        filter_settings,
    )
    from parallelcbf_core.ops.watchdog import (
        DefaultWatchdogRegistry,
        PlateauWatchdog,
        RatioWatchdog,
        ThresholdWatchdog,
        Watchdog,
        WatchdogEvent,
    )

#: exported name -> the module that defines it
_MODULES: dict[str, str] = {
    "CHECK_NAMES": "parallelcbf_core.ops.audit",
    "AuditReport": "parallelcbf_core.ops.audit",
    "CheckResult": "parallelcbf_core.ops.audit",
    "DatasetAudit": "parallelcbf_core.ops.audit",
    "ShardSummary": "parallelcbf_core.ops.audit",
    "AtomicCheckpoint": "parallelcbf_core.ops.checkpoint",
    "CheckpointError": "parallelcbf_core.ops.checkpoint",
    "CheckpointInfo": "parallelcbf_core.ops.checkpoint",
    "CheckpointNotFoundError": "parallelcbf_core.ops.checkpoint",
    "FailureForensics": "parallelcbf_core.ops.forensics",
    "ForensicsDump": "parallelcbf_core.ops.forensics",
    "STAGES": "parallelcbf_core.ops.prereg",
    "AuditThresholds": "parallelcbf_core.ops.prereg",
    "CriteriaReport": "parallelcbf_core.ops.prereg",
    "Criterion": "parallelcbf_core.ops.prereg",
    "CriterionResult": "parallelcbf_core.ops.prereg",
    "PreRegistration": "parallelcbf_core.ops.prereg",
    "SpecError": "parallelcbf_core.ops.prereg",
    "SpecMismatchError": "parallelcbf_core.ops.prereg",
    "ChanceConstrainedSpec": "parallelcbf_core.ops.safety_spec",
    "DualBarrierSpec": "parallelcbf_core.ops.safety_spec",
    "SafetySpec": "parallelcbf_core.ops.safety_spec",
    "build_filter": "parallelcbf_core.ops.safety_spec",
    "filter_settings": "parallelcbf_core.ops.safety_spec",
    "DefaultWatchdogRegistry": "parallelcbf_core.ops.watchdog",
    "PlateauWatchdog": "parallelcbf_core.ops.watchdog",
    "RatioWatchdog": "parallelcbf_core.ops.watchdog",
    "ThresholdWatchdog": "parallelcbf_core.ops.watchdog",
    "Watchdog": "parallelcbf_core.ops.watchdog",
    "WatchdogEvent": "parallelcbf_core.ops.watchdog",
}


def __getattr__(name: str) -> Any:
    module = _MODULES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "CHECK_NAMES",
    "STAGES",
    "AtomicCheckpoint",
    "AuditReport",
    "AuditThresholds",
    "ChanceConstrainedSpec",
    "CheckResult",
    "CheckpointError",
    "CheckpointInfo",
    "CheckpointNotFoundError",
    "CriteriaReport",
    "Criterion",
    "CriterionResult",
    "DatasetAudit",
    "DefaultWatchdogRegistry",
    "DualBarrierSpec",
    "FailureForensics",
    "ForensicsDump",
    "PlateauWatchdog",
    "PreRegistration",
    "RatioWatchdog",
    "SafetySpec",
    "ShardSummary",
    "SpecError",
    "SpecMismatchError",
    "ThresholdWatchdog",
    "Watchdog",
    "WatchdogEvent",
    "build_filter",
    "filter_settings",
]
