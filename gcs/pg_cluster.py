"""A throw-away PostgreSQL server (the tests' and ``lif bench gcs``'s): initdb in a temporary folder, a unix socket
only, a free port.

:func:`pg_cluster` starts one (as the ``postgres`` user when the caller is root: initdb refuses root) and removes
the folder at the end; :func:`postgres_bin` says where the server binaries are and :func:`skip_reason` why none can
start here (None: it can; the PostgreSQL tests skip, the bench leaves its PostgreSQL rows out, saying so).
``tests/run.sh`` installs Debian's ``postgresql`` and ``postgresql-15-postgis-3`` when it runs as root.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

SUPERUSER = "lif"


def postgres_bin() -> Path | None:
    """The folder of ``initdb`` / ``pg_ctl`` (PATH first, then Debian's /usr/lib/postgresql/N/bin, newest)."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(found).resolve().parent  # Debian links them from /usr/lib/postgresql/N/bin
    for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name), reverse=True):
        if (Path(d) / "initdb").is_file() and (Path(d) / "pg_ctl").is_file():
            return Path(d)
    return None


def skip_reason() -> str | None:
    """Why a throw-away cluster cannot be started here (None: it can)."""
    if postgres_bin() is None:
        return "no PostgreSQL server binaries (initdb, pg_ctl): tests/run.sh installs Debian's postgresql as root"
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return "psycopg is not installed (pip install -e '.[postgres]')"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root and there is no 'postgres' user to run initdb as"
    return None


@dataclass(frozen=True)
class PgCluster:
    """A running throw-away server: connect with :meth:`url` (``schema`` picks the store's namespace)."""

    socket_dir: Path
    port: int
    postgis: bool

    def url(self, schema: str = "lif", dbname: str = "postgres") -> str:
        return f"postgresql://{SUPERUSER}@/{dbname}?host={self.socket_dir}&port={self.port}&schema={schema}"


def _free_tcp_port() -> int:
    """A TCP port nothing listens on now. The server binds no TCP address (listen_addresses=''): the port names
    its socket file in a private folder, so what matters is only that a libpq default (5432) is not assumed."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def pg_cluster(timeout_s: float = 60.0) -> Iterator[PgCluster]:
    """Start a cluster (initdb, pg_ctl start -w), yield it, stop it (fast) and delete its folder."""
    bindir = postgres_bin()
    assert bindir is not None, skip_reason()
    root = Path(tempfile.mkdtemp(prefix="lif-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:
        pw = pwd.getpwnam("postgres")
        os.chown(root, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, sock, log = root / "data", root / "sock", root / "server.log"
    port = _free_tcp_port()
    started = False
    try:
        run = [*as_user]
        subprocess.run([*run, str(bindir / "initdb"), "-D", str(data), "-U", SUPERUSER, "--auth=trust",
                        "--encoding=UTF8", "--locale=C", "--no-sync"], check=True, capture_output=True,
                       timeout=timeout_s)
        subprocess.run([*run, "mkdir", "-m", "700", str(sock)], check=True, timeout=timeout_s)
        opts = f"-c listen_addresses='' -k {sock} -p {port} -c max_connections=40 -c shared_buffers=32MB"
        subprocess.run([*run, str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t",
                        str(int(timeout_s)), "-o", opts, "start"], check=True, capture_output=True, timeout=timeout_s)
        started = True
        import psycopg

        with psycopg.connect(PgCluster(sock, port, False).url().split("&schema=")[0], connect_timeout=10) as conn:
            postgis = conn.execute("SELECT 1 FROM pg_available_extensions WHERE name = 'postgis'").fetchone()
        yield PgCluster(sock, port, postgis is not None)
    except subprocess.CalledProcessError as exc:
        tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
        raise RuntimeError(f"throw-away PostgreSQL failed: {exc.cmd[len(as_user):][:2]}: "
                           f"{exc.stderr.decode(errors='replace') if exc.stderr else ''}{tail}") from exc
    finally:
        if started:
            subprocess.run([*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"],
                           capture_output=True, timeout=timeout_s)
        shutil.rmtree(root, ignore_errors=True)
