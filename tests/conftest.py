"""Fixtures shared by the store tests: a throw-away PostgreSQL server (tests/pg_helpers.py) and a store of each
backend. A test that asks for PostgreSQL skips, saying why, where no server binaries or psycopg are installed."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

from tests.pg_helpers import PgCluster, pg_cluster, skip_reason


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PgCluster]:
    """One throw-away cluster for the whole run (started on first use, removed at the end)."""
    reason = skip_reason()
    if reason:
        pytest.skip(reason)
    with pg_cluster() as cluster:
        yield cluster


@pytest.fixture()
def pg_url(pg_server: PgCluster) -> str:
    """A store URL of a schema no other test uses (created by the store on open)."""
    return pg_server.url(schema=f"t_{uuid.uuid4().hex[:16]}")


@pytest.fixture(params=["sqlite", "postgresql"])
def store_db(request: pytest.FixtureRequest, tmp_path) -> str:
    """The ``--db`` of a new store: an SQLite file, or a PostgreSQL URL (the same tests run on both)."""
    if request.param == "sqlite":
        return str(tmp_path / "gcs.sqlite")
    return str(request.getfixturevalue("pg_url"))
