"""deploy/scale/: the configs of a swarm beyond one radio mesh parse, agree with each other and with the code.

* the mavlink-router configs parse (INI-like, configparser), use only options that mavlink-router has and no
  end-of-line comments (which it does not allow), and route what deploy/scale/SCALE.md says;
* the edge examples load with ``edge.config.load_config`` and point at their mesh router's endpoint;
* the layout (deploy/scale/shards.toml): shard cores tile the reported area, ``hears`` follows the margin;
* the PostgreSQL store schema has the tables, columns, keys, checks and indices of gcs/store.py's SQLite one,
  types mapped as SCALE.md says, and the same versions; the PostgreSQL shard table equals the layout;
* the systemd environment files name the shards' ports;
* with ``mavlink-routerd`` on PATH (it is not packaged for pip or Debian: SCALE.md says how to build it), the
  three routers run on loopback and deliver signed LIF traffic exactly as designed; skipped otherwise.
"""

from __future__ import annotations

import collections
import configparser
import functools
import itertools
import re
import shutil
import signal
import sqlite3
import subprocess
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from edge.config import load_config
from gcs.station import GCS_SYSID
from gcs.store import MIGRATIONS, SCHEMA_VERSION, register_migration_functions
from lifcore.bev_grid import BevGrid

ROOT = Path(__file__).resolve().parents[1]
SCALE = ROOT / "deploy" / "scale"
ROUTERS = SCALE / "mavlink-router"
PG = SCALE / "postgres"  # the swarm-wide view over the shards' schemas
PG_STORE = ROOT / "gcs" / "postgres"  # the store's schema versions, applied by gcs/store_pg.py
LAYOUT = tomllib.loads((SCALE / "shards.toml").read_text(encoding="utf-8"))
MESHES = {m["name"]: m for m in LAYOUT["mesh"]}
SHARDS = {s["name"]: s for s in LAYOUT["shard"]}

PEER_IDS = {60100, 60101, 60102, 60104}  # LIF_BOXES_3D, LIF_CENTERS_2D, LIF_UNCERTAINTY_REQUEST, LIF_NODE_STATUS
GCS_IDS = {60103, 60104}  # LIF_FUSED_BOXES, LIF_NODE_STATUS
RADIO_PORT_BASE = 14600  # a UAV's endpoint on its mesh router: 14600 + system id

# --- mavlink-router's options --------------------------------------------------------------------------------------
# The option tables of mavlink-router v4 (github.com/mavlink-router/mavlink-router at c20337b, "v4-8-gc20337b":
# src/main.cpp global_option_table, src/logendpoint.cpp LogEndpoint::option_table, src/endpoint.cpp
# UartEndpoint / UdpEndpoint / TcpEndpoint option_table). Keys and section types are case-insensitive there.
_FILTERS = {f"{kind}{what}{way}" for kind in ("Allow", "Block") for what in ("MsgId", "SrcComp", "SrcSys")
            for way in ("In", "Out")}
ROUTER_OPTIONS = {
    "general": {"TcpServerPort", "ReportStats", "DebugLogLevel", "DeduplicationPeriod", "SnifferSysid", "Log",
                "LogMode", "MavlinkDialect", "MinFreeSpace", "MaxLogFiles", "LogSystemId", "LogTelemetry"},
    "uartendpoint": {"Device", "Baud", "FlowControl", "Group", *_FILTERS},
    "udpendpoint": {"Address", "Mode", "Port", "Filter", "Group", *_FILTERS},
    "tcpendpoint": {"Address", "Port", "RetryTimeout", "Group", *_FILTERS},
}
ROUTER_REQUIRED = {"uartendpoint": {"device"}, "udpendpoint": {"address", "mode"}, "tcpendpoint": {"address", "port"}}


def read_router_conf(path: Path) -> dict[str, dict[str, str]]:
    """``{"UdpEndpoint uav1": {"mode": "Server", ...}, "General": {...}}`` with the checks mavlink-router makes."""
    parser = configparser.ConfigParser(interpolation=None, comment_prefixes=("#", ";"), inline_comment_prefixes=None,
                                       strict=True, empty_lines_in_values=False, delimiters=("=",))
    parser.optionxform = str.lower  # mavlink-router's keys are case-insensitive
    parser.read_string(path.read_text(encoding="utf-8"), source=str(path))
    out = {}
    for section in parser.sections():
        kind, _, name = section.partition(" ")
        options = ROUTER_OPTIONS.get(kind.lower())
        assert options is not None, f"{path.name}: unknown section type [{section}]"
        assert (kind.lower() == "general") == (name == ""), f"{path.name}: [{section}]: endpoints need one name"
        assert " " not in name, f"{path.name}: [{section}]: no spaces in a section's name"
        allowed = {o.lower() for o in options}
        values = dict(parser[section])
        bad = sorted(set(values) - allowed)
        assert not bad, f"{path.name}: [{section}] has options mavlink-router does not know: {bad}"
        missing = ROUTER_REQUIRED.get(kind.lower(), set()) - set(values)
        assert not missing, f"{path.name}: [{section}] lacks {sorted(missing)}"
        for key, value in values.items():
            assert "#" not in value and ";" not in value, (
                f"{path.name}: [{section}] {key} = {value!r}: mavlink-router allows no comment at the end of a line")
        out[section] = values
    return out


def id_list(value: str, bits: int) -> set[int]:
    """A mavlink-router list option ("1,2,3") as integers that fit ``bits``."""
    items = [v.strip() for v in value.split(",")]
    assert all(re.fullmatch(r"\d+", v) for v in items), f"not a list of integers: {value!r}"
    ids = {int(v) for v in items}
    assert all(0 <= v < 2**bits for v in ids), f"{value!r}: values must fit {bits} bits"
    return ids


def sysids(mesh: dict) -> set[int]:
    return {i + 1 for i in mesh["uav_indices"]}


ROUTER_FILES = sorted(ROUTERS.glob("*.conf"))


@pytest.mark.parametrize("path", [*ROUTER_FILES, ROOT / "sim_link" / "radio" / "mavlink-router.conf.example"],
                         ids=lambda p: p.name)
def test_router_configs_use_only_mavlink_router_options(path: Path) -> None:
    conf = read_router_conf(path)
    assert "General" in conf
    for section, values in conf.items():
        kind = section.partition(" ")[0].lower()
        if kind == "udpendpoint":
            assert values["mode"].lower() in ("normal", "server"), f"{section}: Mode {values['mode']!r}"
            if values["mode"].lower() == "server":
                assert "port" in values, f"{section}: Mode = Server needs a Port"
        if "port" in values:
            assert 1 <= int(values["port"]) <= 65535
        for key, value in values.items():
            if key.endswith(("msgidout", "msgidin")) or key == "filter":
                id_list(value, 24)  # MAVLink 2 message ids have 24 bits
            elif "srcsys" in key or "srccomp" in key:
                id_list(value, 8)


def test_router_files_are_the_layouts() -> None:
    assert {p.name for p in ROUTER_FILES} == {Path(m["router_conf"]).name for m in MESHES.values()} | {"backhaul.conf"}


@pytest.mark.parametrize("mesh_name", sorted(MESHES))
def test_mesh_router_routes_as_designed(mesh_name: str) -> None:
    mesh = MESHES[mesh_name]
    conf = read_router_conf(SCALE / mesh["router_conf"])
    endpoints = {s.partition(" ")[2]: v for s, v in conf.items() if s != "General"}
    own = sysids(mesh)
    assert conf["General"]["tcpserverport"] == "0"
    uav_eps = {n: v for n, v in endpoints.items() if n.startswith("uav")}
    assert set(uav_eps) == {f"uav{s}" for s in own}, "one endpoint per UAV of the mesh, named uav<system id>"
    for name, ep in uav_eps.items():
        assert ep["mode"].lower() == "server" and ep["address"] == "0.0.0.0"
        assert int(ep["port"]) == RADIO_PORT_BASE + int(name[3:])
        assert id_list(ep["allowmsgidout"], 24) == PEER_IDS  # the peer exchange, no fused boxes
        assert id_list(ep["allowsrcsysout"], 8) == own  # nothing of the other meshes or of the station
    shard = next(s for s in SHARDS.values() if s["mesh"] == mesh_name)
    gcs_ep = endpoints["lif_gcs"]
    assert gcs_ep["mode"].lower() == "normal"
    assert f"udpin:{gcs_ep['address']}:{gcs_ep['port']}" == shard["listen"]
    assert id_list(gcs_ep["allowmsgidout"], 24) == GCS_IDS
    back = endpoints["backhaul"]
    assert back["mode"].lower() == "normal" and int(back["port"]) == mesh["backhaul_port"]
    assert id_list(back["allowmsgidout"], 24) == GCS_IDS
    assert id_list(back["allowmsgidin"], 24) == GCS_IDS
    assert id_list(back["allowsrcsysout"], 8) == own  # only this mesh's UAVs leave it (never the station, 255)
    assert set(endpoints) == set(uav_eps) | {"lif_gcs", "backhaul"}


def test_backhaul_hands_each_shard_the_meshes_it_hears() -> None:
    conf = read_router_conf(ROUTERS / "backhaul.conf")
    endpoints = {s.partition(" ")[2]: v for s, v in conf.items() if s != "General"}
    assert set(endpoints) == {f"mesh_{m}" for m in MESHES}
    for name, mesh in MESHES.items():
        ep = endpoints[f"mesh_{name}"]
        assert ep["mode"].lower() == "server" and int(ep["port"]) == mesh["backhaul_port"]
        assert id_list(ep["allowmsgidout"], 24) == GCS_IDS
        heard = {m for s in SHARDS.values() if s["mesh"] == name for m in s["hears"] if m != name}
        assert id_list(ep["allowsrcsysout"], 8) == set().union(*(sysids(MESHES[m]) for m in heard))


# --- the layout -----------------------------------------------------------------------------------------------------

def _grown(rect_x: list[float], rect_y: list[float], margin: float) -> tuple[float, float, float, float]:
    return rect_x[0] - margin, rect_x[1] + margin, rect_y[0] - margin, rect_y[1] + margin


def _meets(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    """Half-open rectangles (x0, x1, y0, y1) share a point."""
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def test_layout_sysids_and_margin() -> None:
    indices = [i for m in MESHES.values() for i in m["uav_indices"]]
    assert len(indices) == len(set(indices)), "a UAV index (system id) is in two meshes"
    assert all(0 <= i <= 253 for i in indices), "system ids 1..254: 255 is the ground station's"
    assert GCS_SYSID == 255
    grid = BevGrid()
    assert LAYOUT["world"]["margin_m"] == max(-grid.x_min_m, grid.x_max_m, -grid.y_min_m, grid.y_max_m)
    ports = [m["backhaul_port"] for m in MESHES.values()]
    assert len(ports) == len(set(ports))


def test_shard_cores_tile_everything_a_uav_can_report() -> None:
    margin = LAYOUT["world"]["margin_m"]
    cores = {n: (*s["core_x_m"], *s["core_y_m"]) for n, s in SHARDS.items()}
    names = sorted(cores)
    for i, a in enumerate(names):
        assert cores[a][0] < cores[a][1] and cores[a][2] < cores[a][3]
        for b in names[i + 1:]:
            assert not _meets(cores[a], cores[b]), f"shard cores {a} and {b} overlap: an object would have two owners"
    # every point of every mesh's area grown by the margin lies in some core (exact, on the breakpoint grid)
    for mesh in MESHES.values():
        reach = _grown(mesh["area_x_m"], mesh["area_y_m"], margin)
        xs = sorted({reach[0], reach[1], *(c[k] for c in cores.values() for k in (0, 1)
                                           if reach[0] < c[k] < reach[1])})
        ys = sorted({reach[2], reach[3], *(c[k] for c in cores.values() for k in (2, 3)
                                           if reach[2] < c[k] < reach[3])})
        for x0, x1 in itertools.pairwise(xs):
            for y0, y1 in itertools.pairwise(ys):
                cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
                assert any(c[0] <= cx < c[1] and c[2] <= cy < c[3] for c in cores.values()), (
                    f"mesh {mesh['name']}: ({cx:.1f}, {cy:.1f}) m is reported on by its UAVs but owned by no shard")


def test_each_shard_hears_every_mesh_that_can_see_its_core() -> None:
    margin = LAYOUT["world"]["margin_m"]
    for shard in SHARDS.values():
        core = (*shard["core_x_m"], *shard["core_y_m"])
        must = {m for m, mesh in MESHES.items() if _meets(_grown(mesh["area_x_m"], mesh["area_y_m"], margin), core)}
        assert shard["mesh"] in shard["hears"]
        assert set(shard["hears"]) == must | {shard["mesh"]}, f"shard {shard['name']}"
    assert sorted(s["mesh"] for s in SHARDS.values()) == sorted(MESHES), "one shard per mesh router host"


@pytest.mark.parametrize("mesh_name", sorted(MESHES))
def test_edge_examples_join_their_mesh(mesh_name: str) -> None:
    mesh = MESHES[mesh_name]
    cfg = load_config(SCALE / mesh["edge_example"])
    assert cfg.node.uav_index in mesh["uav_indices"]
    assert cfg.radio.url == f"udpout:{mesh['radio_address']}:{RADIO_PORT_BASE + cfg.node.system_id}"
    assert cfg.gcs.url == "", "fused boxes go on the radio link, through the mesh router"
    assert cfg.radio.key_file and not cfg.radio.accept_unsigned
    assert cfg.camera.source == "opencv" and len(cfg.camera.devices) == 5


def test_systemd_env_files_name_the_shards_ports() -> None:
    unit = configparser.ConfigParser(interpolation=None, strict=False)
    unit.optionxform = str
    unit.read_string((SCALE / "systemd" / "lif-gcs@.service").read_text(encoding="utf-8"))
    exec_start = unit["Service"]["ExecStart"]
    assert unit["Service"]["EnvironmentFile"] == "/etc/lif/gcs-shard-%i.env"
    assert "--db /var/lib/lif/gcs-%i.sqlite" in exec_start
    used = set(re.findall(r"\$\{(\w+)\}", exec_start))
    for shard in SHARDS.values():
        assert shard["sqlite_db"] == f"/var/lib/lif/gcs-{shard['name']}.sqlite"
        env = {}
        for line in (SCALE / "systemd" / f"gcs-shard-{shard['name']}.env").read_text(encoding="utf-8").splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                key, sep, value = line.partition("=")
                assert sep and re.fullmatch(r"[A-Z_]+", key), line
                env[key] = value
        assert set(env) == used
        assert env["LIF_GCS_LISTEN"] == shard["listen"]
        assert int(env["LIF_GCS_HTTP_PORT"]) == shard["http_port"]


# --- the store: SQLite (gcs/store.py) and PostgreSQL (deploy/scale/postgres) ------------------------------------------

# SQLite declared type -> PostgreSQL type; the JSON text columns become jsonb; the rowid ids become identities.
TYPE_MAP = {"INTEGER": "BIGINT", "REAL": "DOUBLE PRECISION", "TEXT": "TEXT", "BLOB": "BYTEA"}
JSON_COLUMNS = {("frames", "uavs"), ("frames", "tracker_state"), ("object_blocks", "seen_by"),
                ("uav_status", "status")}
# the object blocks' arrays: little-endian BLOBs in SQLite, arrays in PostgreSQL (unnest in SQL)
ARRAY_COLUMNS = {("object_blocks", "track_id"): "BIGINT[]",
                 **{("object_blocks", c): "DOUBLE PRECISION[]"
                    for c in ("x", "y", "z", "l", "w", "h", "yaw", "score", "vx", "vy")}}
IDENTITY_COLUMNS = {("frames", "id"), ("messages", "id"), ("uav_status", "id")}


def _strip_sql(text: str) -> str:
    text = re.sub(r"--[^\n]*", "", text)
    return re.sub(r"DO\s+\$\$.*?\$\$\s*;", "", text, flags=re.S)  # the version guards


def _split_top(text: str) -> list[str]:
    """Split on commas outside parentheses."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "(") - (ch == ")")
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    return [*parts, cur.strip()] if cur.strip() else parts


def _column(defn: str) -> tuple[str, dict]:
    name, rest = defn.split(None, 1)
    upper = " ".join(rest.upper().split())
    type_ = re.match(r"(DOUBLE PRECISION|[A-Z]+)(\[\])?", upper).group(0)
    default = re.search(r"(?<!BY )DEFAULT\s+(-?[\d.]+)", upper)
    ref = re.search(r"REFERENCES\s+(\w+)\s*\((\w+)\)(?:\s+ON DELETE\s+(SET NULL|CASCADE))?", upper)
    check = re.search(r"CHECK\s*(\(.*\))", upper)
    return name, {
        "type": type_, "not_null": "NOT NULL" in upper or "PRIMARY KEY" in upper,
        "pk": "PRIMARY KEY" in upper, "identity": "GENERATED BY DEFAULT AS IDENTITY" in upper,
        "default": None if default is None else float(default.group(1)),
        "ref": None if ref is None else (ref.group(1).lower(), ref.group(2).lower(), ref.group(3)),
        "check": None if check is None else check.group(1),
    }


def parse_schema(scripts: list[str]) -> dict:
    """CREATE TABLE / ALTER TABLE ADD COLUMN / CREATE INDEX / DROP INDEX of the scripts, applied in order."""
    tables: dict[str, dict] = {}
    indices: dict[str, tuple[str, tuple[str, ...]]] = {}
    for script in scripts:
        for stmt in (s.strip() for s in _strip_sql(script).split(";")):
            if m := re.match(r"CREATE TABLE (\w+) \((.*)\)$", stmt, flags=re.S):
                cols, pk = {}, None
                for part in _split_top(m.group(2)):
                    if k := re.match(r"PRIMARY KEY \((.*)\)", part):
                        pk = tuple(c.strip() for c in k.group(1).split(","))
                    else:
                        name, col = _column(part)
                        cols[name] = col
                pk = pk or tuple(n for n, c in cols.items() if c["pk"])
                tables[m.group(1)] = {"columns": cols, "pk": pk}
            elif m := re.match(r"ALTER TABLE (\w+) ADD COLUMN (.*)$", stmt, flags=re.S):
                name, col = _column(m.group(2))
                tables[m.group(1)]["columns"][name] = col
            elif m := re.match(r"CREATE INDEX (\w+) ON (\w+) \((.*)\)$", stmt, flags=re.S):
                indices[m.group(1)] = (m.group(2), tuple(c.strip() for c in m.group(3).split(",")))
            elif m := re.match(r"DROP INDEX (\w+)$", stmt):
                del indices[m.group(1)]  # KeyError: a migration drops an index no earlier one made
            elif m := re.match(r"DROP TABLE (\w+)( CASCADE)?$", stmt):
                del tables[m.group(1)]  # KeyError: a migration drops a table no earlier one made
                indices = {k: v for k, v in indices.items() if v[0] != m.group(1)}
            else:
                # the version row, and rows a migration moves from one table to another
                assert re.fullmatch(r"|INSERT INTO schema_version .*|INSERT INTO \w+ \(.*\)\s+SELECT .*", stmt,
                                    flags=re.S), stmt
    return {"tables": tables, "indices": indices}


PG_FILES = sorted(PG_STORE.glob("0*_store_v*.sql"))


@functools.cache
def sqlite_schema() -> dict:
    return parse_schema(MIGRATIONS)


@functools.cache
def postgres_schema() -> dict:
    return parse_schema([p.read_text(encoding="utf-8") for p in PG_FILES])


def test_schema_parser_reads_sqlite_as_sqlite_does() -> None:
    """The parser used for both sides agrees with SQLite's own view of gcs/store.py's schema."""
    lite = sqlite_schema()
    db = sqlite3.connect(":memory:")
    register_migration_functions(db)
    for script in MIGRATIONS:
        db.executescript(script)
    tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert tables == set(lite["tables"])
    for table, spec in lite["tables"].items():
        info = db.execute(f"PRAGMA table_info({table})").fetchall()  # cid, name, type, notnull, dflt, pk
        assert [r[1] for r in info] == list(spec["columns"])
        assert [r[2] for r in info] == [c["type"] for c in spec["columns"].values()]
        assert tuple(r[1] for r in sorted(info, key=lambda r: r[5]) if r[5]) == spec["pk"]
        for r in info:
            assert (r[3] == 1 or r[5] > 0) == spec["columns"][r[1]]["not_null"], (table, r[1])
        fks = {r[3]: (r[2], r[4], r[6]) for r in db.execute(f"PRAGMA foreign_key_list({table})")}
        assert fks == {n: (c["ref"][0], c["ref"][1], c["ref"][2]) for n, c in spec["columns"].items() if c["ref"]}
    idx = {r[1]: r[2] for r in db.execute("SELECT type, name, tbl_name FROM sqlite_master WHERE type = 'index' "
                                            "AND name NOT LIKE 'sqlite_autoindex%'")}
    assert idx == {n: t for n, (t, _) in lite["indices"].items()}


def test_postgres_store_mirrors_sqlite_store() -> None:
    lite_schema, pg_schema = sqlite_schema(), postgres_schema()
    assert list(pg_schema["tables"]) == list(lite_schema["tables"])
    for table, lite in lite_schema["tables"].items():
        pg = pg_schema["tables"][table]
        assert list(pg["columns"]) == list(lite["columns"]), f"{table}: columns differ (names or order)"
        assert pg["pk"] == lite["pk"], table
        for name, lc in lite["columns"].items():
            pc = pg["columns"][name]
            want = ("JSONB" if (table, name) in JSON_COLUMNS
                    else ARRAY_COLUMNS.get((table, name)) or TYPE_MAP[lc["type"]])
            assert pc["type"] == want, f"{table}.{name}: {pc['type']}, expected {want}"
            assert pc["identity"] == ((table, name) in IDENTITY_COLUMNS), f"{table}.{name}"
            for key in ("not_null", "default", "ref", "check"):
                assert pc[key] == lc[key], f"{table}.{name} {key}: {pc[key]} vs {lc[key]}"
    assert pg_schema["indices"] == lite_schema["indices"]
    for table, name in JSON_COLUMNS:
        assert lite_schema["tables"][table]["columns"][name]["type"] == "TEXT"


def test_postgres_migrations_follow_the_store_versions() -> None:
    from gcs.store_pg import PG_MIGRATIONS

    assert [p.name for p in PG_FILES] == [f"{v:03d}_store_v{v}.sql" for v in range(1, SCHEMA_VERSION + 1)]
    assert PG_MIGRATIONS == [p.read_text(encoding="utf-8") for p in PG_FILES]  # what the store runs
    for version, path in enumerate(PG_FILES, start=1):
        text = path.read_text(encoding="utf-8")
        body = _strip_sql(text)
        # the store runs each file inside its own transaction: a COMMIT in it would end that early
        assert not re.search(r"^\s*(BEGIN|COMMIT)\s*;", body, flags=re.M | re.I), path.name
        assert re.search(rf"INSERT INTO schema_version \(version, applied_us\)\s*VALUES \({version},", text)
        guard = "already has a schema_version table" if version == 1 else f"version {version} applies to a schema"
        assert guard in text, f"{path.name}: no guard against applying it to the wrong version"
    assert not list(PG.glob("0*_store_v*.sql")), "the store's versions live in gcs/postgres only (one copy)"


def test_postgres_shard_table_is_the_layout() -> None:
    text = (PG / "100_global.sql").read_text(encoding="utf-8")
    rows = re.findall(r"\('(\w+)', '(\w+)', (-?[\d.]+), (-?[\d.]+), (-?[\d.]+), (-?[\d.]+)\)", text)
    assert {r[0]: (r[1], *map(float, r[2:])) for r in rows} == {
        n: (s["pg_schema"], *s["core_x_m"], *s["core_y_m"]) for n, s in SHARDS.items()}
    for shard in SHARDS.values():  # one SELECT per shard schema in the ownership view
        assert f"FROM {shard['pg_schema']}.object_blocks b" in text
        assert f"JOIN {shard['pg_schema']}.frames f ON f.id = b.frame_id" in text
        assert f"JOIN lif_global.shards s ON s.name = '{shard['name']}'" in text
    assert text.count("UNION ALL") == len(SHARDS) - 1


# --- the routers on loopback (needs mavlink-routerd) ------------------------------------------------------------------

@pytest.mark.skipif(shutil.which("mavlink-routerd") is None, reason="mavlink-routerd is not installed (SCALE.md)")
def test_routers_deliver_signed_lif_traffic_as_designed(tmp_path: Path) -> None:
    from lifcore.mavlink import codec
    from lifcore.mavlink.secure_link import SecureLink
    from lifcore.mavlink.transport import free_udp_base_port, open_transport

    ports = sorted({int(v["port"]) for p in ROUTER_FILES for v in read_router_conf(p).values() if "port" in v})
    shift = free_udp_base_port(ports[-1] - ports[0] + 1) - ports[0]
    procs = []
    try:
        for path in ROUTER_FILES:  # the same files, on loopback and moved to free ports
            text = path.read_text(encoding="utf-8")
            text = re.sub(r"^(Address = )10\.40\.0\.1$", r"\g<1>127.0.0.1", text, flags=re.M)
            text = re.sub(r"^(Port = )(\d+)$", lambda m: f"{m.group(1)}{int(m.group(2)) + shift}", text, flags=re.M)
            (tmp_path / path.name).write_text(text, encoding="utf-8")
            log = (tmp_path / f"{path.stem}.log").open("w")
            procs.append(subprocess.Popen(["mavlink-routerd", "-c", str(tmp_path / path.name), "-d",
                                           str(tmp_path / "no-conf-dir")], stdout=log, stderr=log))
        time.sleep(0.5)
        assert all(p.poll() is None for p in procs), "a router exited: see its log in " + str(tmp_path)
        key = bytes(range(32))
        uavs = {s: SecureLink(open_transport(f"udpout:127.0.0.1:{RADIO_PORT_BASE + s + shift}"), key, s - 1, s, 191)
                for m in MESHES.values() for s in sysids(m)}
        gcs = {}
        for name, shard in SHARDS.items():
            host, port = shard["listen"].removeprefix("udpin:").rsplit(":", 1)
            gcs[name] = SecureLink(open_transport(f"udpin:{host}:{int(port) + shift}"), key, 250, GCS_SYSID, 190)
        got: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        boxes = np.zeros((3, 7))
        boxes[:, 3:6] = (4.5, 1.9, 1.5)
        for frame_seq in range(2):  # the first round teaches the Server endpoints where each UAV is
            t_us = time.time_ns() // 1000
            for link in uavs.values():
                for m in (codec.encode_boxes_3d(boxes, np.full(3, 0.8), (0.0, 0.0), t_us, frame_seq)
                          + codec.encode_centers_2d(boxes[:, :2], np.full(3, 0.7), (0.0, 0.0), t_us, frame_seq)
                          + [codec.encode_uncertainty_request(np.ones((32, 32), bool), 6.4, (0.0, 0.0), t_us,
                                                              frame_seq)]
                          + codec.encode_fused_boxes(boxes, np.full(3, 0.9), (0.0, 0.0), t_us, frame_seq)
                          + [codec.encode_node_status(codec.NodeStatus(frames_done=frame_seq))]):
                    link.send(m)
            for link in gcs.values():
                link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 4))
            time.sleep(0.3)
            receivers = [*((f"uav{s}", li) for s, li in uavs.items()), *((f"gcs_{n}", li) for n, li in gcs.items())]
            for name, link in receivers:
                while data := link.transport.recv(0.02):
                    for msg in link.accept_frames(data):
                        got[name][(msg.get_msgId(), msg.get_srcSystem())] += 1
        for mesh in MESHES.values():
            for s in sysids(mesh):
                want = {(i, peer) for i in PEER_IDS for peer in sysids(mesh) - {s}}
                assert set(got[f"uav{s}"]) == want, f"uav{s}"
        for name, shard in SHARDS.items():
            heard = set().union(*(sysids(MESHES[m]) for m in shard["hears"]))
            assert set(got[f"gcs_{name}"]) == {(i, s) for i in GCS_IDS for s in heard}, f"shard {name}"
        for link in [*uavs.values(), *gcs.values()]:
            c = link.counters()
            assert all(c[k] == 0 for k in ("unsigned", "bad_signature", "replay", "unknown_id", "crc", "malformed"))
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(5)
