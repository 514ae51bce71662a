"""ParallelCBF core library: environments, safety filters, algorithms, ops and data schemas.

Never imports prefect or duckdb: orchestration and the ledger depend on this, not the reverse.
"""

__version__ = "0.1.0"
