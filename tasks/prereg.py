"""Committing a campaign's pre-registration: the canonical artifact, and its ledger entry."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ledger import Ledger
from parallelcbf_core.ops.prereg import PreRegistration, SpecMismatchError
from parallelcbf_core.settings import plain


@dataclass(frozen=True)
class CommittedSpec:
    """A committed spec: where its canonical JSON lives and the SHA-256 every stage checks."""

    spec: PreRegistration
    sha256: str
    path: Path


def committed_path(runs_dir: str | os.PathLike[str], spec: PreRegistration) -> Path:
    """``runs/prereg/<campaign>-<sha256>.json``: content-addressed, so commits never clash."""
    return Path(runs_dir) / "prereg" / f"{spec.name}-{spec.sha256()}.json"


def commit_spec(
    spec_path: str | os.PathLike[str], runs_dir: str | os.PathLike[str]
) -> CommittedSpec:
    """Validate the spec at ``spec_path``, write its canonical JSON into ``runs_dir`` and record
    it in the ledger as a ``prereg`` artifact (its metadata carries the ``environment`` and
    ``safety`` sections, so SQL reaches the env and filter settings from any artifact whose
    lineage leads to the spec).
    Committing the same content again is a no-op that returns the same hash (and records
    nothing twice)."""
    spec = PreRegistration.from_yaml(spec_path)
    target = committed_path(runs_dir, spec)
    ledger = Ledger.in_runs_dir(runs_dir)
    if target.exists() and ledger.path.exists():
        recorded = ledger.query(
            "SELECT count(*) AS n FROM artifacts WHERE kind = 'prereg' AND sha256 = ?",
            [spec.sha256()],
        )
        if recorded.column("n")[0].as_py() > 0:
            PreRegistration.verify(target, spec.sha256())  # the artifact on disk is intact
            return CommittedSpec(spec, spec.sha256(), target)
    sha = spec.commit_to_artifact(target)
    with ledger.writer() as writer:
        writer.record_artifact(
            target, "prereg", sha256=sha, stage="prereg",
            metadata={"campaign": spec.name, "source": str(spec_path),
                      "environment": plain(spec.environment),
                      "safety": plain(spec.safety)},
        )
    return CommittedSpec(spec, sha, target)


def refuse_changed_spec(ledger: Ledger, spec: PreRegistration, campaign: str) -> None:
    """``SpecMismatchError`` naming every changed field when ``spec`` is a campaign that was
    committed and collected under other settings (the spec was edited after collection)."""
    rows = ledger.query(
        "SELECT p.path, p.sha256 FROM artifacts AS p WHERE p.kind = 'prereg' "
        "AND p.metadata->>'$.campaign' = ? AND EXISTS (SELECT 1 FROM artifacts AS s "
        "WHERE s.kind = 'shard' AND s.metadata->>'$.prereg_sha256' = p.sha256) "
        "ORDER BY p.seq DESC LIMIT 1", [spec.name]).to_pylist()
    if rows:
        committed = PreRegistration.verify(ledger.resolve_path(rows[0]["path"]), rows[0]["sha256"])
        raise SpecMismatchError(
            f"{campaign}: campaign {spec.name!r} was collected under the spec committed as "
            f"{rows[0]['sha256'][:12]}, and its settings changed since: "
            f"{'; '.join(spec.changes(committed))}; restore them, or give the changed campaign "
            "a new name and collect it")
