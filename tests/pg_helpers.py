"""The tests' throw-away PostgreSQL server: :mod:`gcs.pg_cluster` (one implementation, shared with ``lif bench
gcs``)."""

from gcs.pg_cluster import PgCluster, pg_cluster, postgres_bin, skip_reason

__all__ = ["PgCluster", "pg_cluster", "postgres_bin", "skip_reason"]
