"""The store a ``--db`` names: an SQLite file (the default, :class:`gcs.store.GcsStore`) or a ``postgresql://``
URL (:class:`gcs.store_pg.PgStore`), both behind :class:`gcs.store.Store`."""

from __future__ import annotations

from pathlib import Path

from gcs.store import GcsStore, Store, is_postgres_url

__all__ = ["open_store"]


def open_store(db: str | Path, *, create: bool = True) -> Store:
    """The store ``db`` names. ``create=False`` refuses one that does not exist yet (readers: the exporter)."""
    if is_postgres_url(db):
        from gcs.store_pg import PgStore  # psycopg only where PostgreSQL is used

        return PgStore(str(db), create=create)
    return GcsStore(db, create=create)
