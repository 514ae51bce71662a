"""The ledger's storage: one base table and the public SQL views derived from it.

Everything lives in ``ledger_entries`` (the chain); the views only extract JSON fields from its
``payload`` column, so the chain protects every value a view shows. Views hold no data, so a
writer recreates any that are missing or differ from these definitions, and ``verify`` reports
such a difference (an edited view could hide rows from users' queries).
"""

from __future__ import annotations

import functools
from typing import Any

import duckdb

from ledger import catalog
from ledger.errors import LedgerIntegrityError

#: bump when the table or a view changes shape; stored in the ``ledger_meta`` view
SCHEMA_VERSION = 2

TABLE_DDL = """
CREATE TABLE IF NOT EXISTS ledger_entries (
    seq BIGINT NOT NULL,
    kind VARCHAR NOT NULL,
    created_at VARCHAR NOT NULL,
    payload VARCHAR NOT NULL,
    prev_hash VARCHAR NOT NULL,
    entry_hash VARCHAR NOT NULL
)
"""

#: name -> SELECT; each becomes ``CREATE OR REPLACE VIEW name AS ...``
VIEWS: dict[str, str] = {
    "ledger_meta": f"SELECT {SCHEMA_VERSION} AS schema_version",
    "entries": """
        SELECT seq, kind, payload, prev_hash, entry_hash, created_at
        FROM ledger_entries ORDER BY seq
    """,
    "runs": """
        WITH started AS (
            SELECT payload->>'$.run_id' AS run_id, payload->>'$.flow' AS flow,
                   payload->>'$.campaign' AS campaign,
                   payload->>'$.prereg_sha256' AS prereg_sha256,
                   created_at AS started_at, payload->'$.parameters' AS parameters,
                   payload->>'$.code_version' AS code_version,
                   payload->'$.environment' AS environment, payload->'$.safety' AS safety, seq
            FROM ledger_entries WHERE kind = 'run_started'
        ), finished AS (
            SELECT payload->>'$.run_id' AS run_id,
                   arg_max(payload->>'$.status', seq) AS status,
                   arg_max(created_at, seq) AS finished_at
            FROM ledger_entries WHERE kind = 'run_finished' GROUP BY 1
        )
        SELECT s.run_id, s.flow, s.campaign, s.prereg_sha256,
               coalesce(f.status, 'running') AS status, s.started_at, f.finished_at,
               s.parameters, s.code_version, s.environment, s.safety
        FROM started AS s LEFT JOIN finished AS f ON s.run_id = f.run_id
        ORDER BY s.seq
    """,
    "artifacts": """
        SELECT payload->>'$.sha256' AS sha256, payload->>'$.kind' AS kind,
               payload->>'$.path' AS path, CAST(payload->>'$.bytes' AS BIGINT) AS bytes,
               CAST(payload->>'$.rows' AS BIGINT) AS rows, payload->>'$.run_id' AS run_id,
               payload->>'$.stage' AS stage, created_at,
               nullif(payload->'$.metadata', 'null'::JSON) AS metadata, seq
        FROM ledger_entries WHERE kind = 'artifact' ORDER BY seq
    """,
    "lineage": """
        SELECT DISTINCT payload->>'$.sha256' AS child_sha256,
               unnest(json_extract_string(payload, '$.parents[*]')) AS parent_sha256
        FROM ledger_entries WHERE kind = 'artifact'
    """,
    "gates": """
        SELECT payload->>'$.run_id' AS run_id, payload->>'$.stage' AS stage,
               payload->>'$.metric' AS metric, CAST(payload->>'$.value' AS DOUBLE) AS value,
               CAST(payload->>'$.threshold' AS DOUBLE) AS threshold,
               CAST(payload->>'$.passed' AS BOOLEAN) AS passed, created_at,
               payload->>'$.op' AS op, payload->>'$.message' AS message, seq
        FROM ledger_entries WHERE kind = 'gate' ORDER BY seq
    """,
    "yields": """
        SELECT payload->>'$.run_id' AS run_id, payload->>'$.prereg_sha256' AS prereg_sha256,
               payload->>'$.bucket' AS bucket, CAST(payload->>'$.attempts' AS BIGINT) AS attempts,
               CAST(payload->>'$.accepted' AS BIGINT) AS accepted,
               CAST(payload->>'$.observed_yield' AS DOUBLE) AS observed_yield,
               CAST(payload->>'$.predicted_yield' AS DOUBLE) AS predicted_yield,
               CAST(payload->>'$.delta_pp' AS DOUBLE) AS delta_pp,
               CAST(payload->>'$.delta_sigma' AS DOUBLE) AS delta_sigma, created_at, seq
        FROM ledger_entries WHERE kind = 'yield' ORDER BY seq
    """,
    "evaluations": """
        SELECT payload->>'$.run_id' AS run_id, payload->>'$.stage' AS stage,
               payload->>'$.scene' AS scene, CAST(payload->>'$.episodes' AS BIGINT) AS episodes,
               CAST(payload->>'$.success' AS BIGINT) AS success,
               CAST(payload->>'$.collision' AS BIGINT) AS collision,
               CAST(payload->>'$.out_of_arena' AS BIGINT) AS out_of_arena,
               CAST(payload->>'$.timeout' AS BIGINT) AS timeout, created_at, seq
        FROM ledger_entries WHERE kind = 'evaluation' ORDER BY seq
    """,
}


def _create(con: Any) -> None:
    con.execute(TABLE_DDL)
    for name, select in VIEWS.items():
        con.execute(f"CREATE OR REPLACE VIEW {name} AS {select}")


def view_definitions(con: Any) -> dict[str, str]:
    """The SQL DuckDB stores for each non-internal view of the main schema."""
    return catalog.view_sql(con)


@functools.cache
def expected_view_definitions() -> dict[str, str]:
    """The views as this DuckDB normalises them, from a scratch in-memory database: the
    reference ``verify`` and writers compare a ledger's views against."""
    con = duckdb.connect()
    try:
        _create(con)
        return {name: sql for name, sql in view_definitions(con).items() if name in VIEWS}
    finally:
        con.close()


def has_entries_table(con: Any) -> bool:
    return catalog.table_sql(con) is not None


def ensure_schema(con: Any, path: object) -> None:
    """Create the table if needed and (re)create any view that is missing or differs; run
    inside the writer's transaction so a failed batch leaves no schema change behind either.
    Refuses a database holding objects the ledger did not create (``ledger.catalog``)."""
    catalog.refuse_foreign(con, path, "append to")
    current = view_definitions(con)
    if "ledger_meta" in current:
        version = int(con.execute("SELECT schema_version FROM ledger_meta").fetchall()[0][0])
        if version > SCHEMA_VERSION:
            raise LedgerIntegrityError(
                f"ledger schema version {version} is newer than this code's {SCHEMA_VERSION}; "
                "upgrade parallelcbf before writing to it"
            )
    stale = any(current.get(name) != sql for name, sql in expected_view_definitions().items())
    if stale or not has_entries_table(con):
        _create(con)
