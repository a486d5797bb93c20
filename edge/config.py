"""The edge node's configuration: a TOML file, then ``--set section.key=value`` overrides.

    cfg = load_config("/etc/lif/edge-0.toml", {"exchange.budget_bytes": "1500"})
    print(config_to_toml(cfg))          # what `lif edge run --print-config` shows

Typed frozen dataclasses, one per table (``[node]``, ``[models]``, ``[autopilot]``, ``[camera]``,
``[radio]``, ``[gcs]``, ``[timing]``, ``[exchange]``), loaded by :mod:`lifcore.typed_toml` (the rules
the training config follows too): unknown tables or keys and values of the wrong type are errors
(:class:`ConfigError`, naming the dotted key): a typo must not silently run the default. An integer
is accepted where a float is expected; floats must be finite. A key left out takes its default.

Relative paths (``models.dir``, ``node.log_path``, ``camera.dataset``, ``radio.key_file``, ...) are
relative to the **current directory** of the process, not to the config file; the systemd unit sets
``WorkingDirectory=``, and the shipped example uses absolute paths. ``edge/deploy/edge.example.toml``
lists and explains every key.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from edge.exchange import RANKINGS, ExchangeConfig
from edge.model_files import SHIPPED_MODELS
from edge.pose.gates import DEFAULT_MAX_ACCEL_M_S2, DEFAULT_MAX_SPEED_M_S
from edge.pose.source import DEFAULT_MAX_POSE_AGE_MS
from lifcore.errors import LifError
from lifcore.mavlink.transport import parse_link_url
from lifcore.typed_toml import build, coerce, read_toml

CAMERA_SOURCES = ("replay", "opencv")
SPLITS = ("train", "val", "test")


class ConfigError(LifError, ValueError):
    """An invalid edge configuration: the message names the file or override and the dotted key."""


def _check(ok: bool, key: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"{key} {msg}")


def _check_url(url: str, key: str, allow_empty: bool = False) -> None:
    if allow_empty and url == "":
        return
    try:
        parse_link_url(url)
    except ValueError as exc:
        raise ConfigError(f"{key}: {exc}") from None


@dataclass(frozen=True)
class NodeConfig:
    """Who this node is. Its MAVLink system id is ``uav_index + 1`` (the replay swarm's convention)."""

    uav_index: int = 0
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    log_path: str = ""  # per-frame JSON lines; "" = none
    predictions_path: str = ""  # per-frame single-agent and fused boxes (JSON lines, world frame); "" = none
    status_period_s: float = 1.0

    def __post_init__(self) -> None:
        _check(0 <= self.uav_index <= 253, "node.uav_index",
               f"must be in 0..253 (system id 1..254; 255 is the ground station), got {self.uav_index}")
        _check(1 <= self.component_id <= 255, "node.component_id", f"must be in 1..255, got {self.component_id}")
        _check(self.status_period_s > 0, "node.status_period_s", f"must be > 0, got {self.status_period_s}")

    @property
    def system_id(self) -> int:
        """MAVLink system id of the node."""
        return self.uav_index + 1


@dataclass(frozen=True)
class ModelsConfig:
    """The exported ONNX models (``lif export``): a folder and two file names in it."""

    dir: str = str(SHIPPED_MODELS)  # the models installed with the package, wherever it runs from
    encoder: str = "encoder.onnx"
    fusion: str = "fusion_full.onnx"  # "" = a box-only node that late-fuses
    threads: int = 2  # onnxruntime intra-op threads

    def __post_init__(self) -> None:
        _check(self.dir != "", "models.dir", "must not be empty")
        _check(self.encoder != "", "models.encoder", "must not be empty")
        _check(self.threads >= 1, "models.threads", f"must be >= 1, got {self.threads}")

    @property
    def encoder_path(self) -> Path:
        return Path(self.dir) / self.encoder

    @property
    def fusion_path(self) -> Path | None:
        """None for a box-only node (``fusion = ""``)."""
        return Path(self.dir) / self.fusion if self.fusion else None


@dataclass(frozen=True)
class AutopilotConfig:
    """The autopilot link (pose telemetry, CAMERA_TRIGGER, TIMESYNC) and how far its telemetry is trusted."""

    url: str = "udpin:0.0.0.0:14540"
    silent_timeout_s: float = 5.0  # no HEARTBEAT + pose within this at startup: error
    max_pose_age_ms: int = DEFAULT_MAX_POSE_AGE_MS  # pose of telemetry that arrived longer before the capture: dropped
    max_speed_m_s: float = DEFAULT_MAX_SPEED_M_S  # motion gates (edge.pose.gates): multirotor defaults
    max_accel_m_s2: float = DEFAULT_MAX_ACCEL_M_S2
    key_file: str = ""  # the autopilot link's MAVLink 2 signing key; "" = the link is not signed

    def __post_init__(self) -> None:
        _check_url(self.url, "autopilot.url")
        _check(self.silent_timeout_s > 0, "autopilot.silent_timeout_s", f"must be > 0, got {self.silent_timeout_s}")
        _check(self.max_pose_age_ms > 0, "autopilot.max_pose_age_ms", f"must be > 0, got {self.max_pose_age_ms}")
        _check(self.max_speed_m_s > 0, "autopilot.max_speed_m_s", f"must be > 0, got {self.max_speed_m_s}")
        _check(self.max_accel_m_s2 > 0, "autopilot.max_accel_m_s2", f"must be > 0, got {self.max_accel_m_s2}")


@dataclass(frozen=True)
class CameraConfig:
    """Where images come from: a UAV3D-format dataset (``replay``) or 5 OpenCV devices (``opencv``)."""

    source: str = "replay"
    dataset: str = ""  # replay: the dataset folder
    split: str = "val"  # replay
    scene: str = ""  # replay: "scene_0001", "0001" or "1"
    devices: tuple[str, ...] = ()  # opencv: 5 of /dev/videoN, an index, rtsp://..., a file (CAMERA_NAMES order)
    calibration: str = ""  # opencv: rig TOML; "" = the UAV3D rig scaled to the frame size
    rate_hz: float = 2.0  # opencv: frames per second at most

    def __post_init__(self) -> None:
        _check(self.source in CAMERA_SOURCES, "camera.source", f"must be one of {CAMERA_SOURCES}, got {self.source!r}")
        _check(self.split in SPLITS, "camera.split", f"must be one of {SPLITS}, got {self.split!r}")
        _check(all(d.strip() for d in self.devices), "camera.devices", "must not contain empty entries")
        _check(self.rate_hz > 0, "camera.rate_hz", f"must be > 0, got {self.rate_hz}")


@dataclass(frozen=True)
class RadioConfig:
    """The link to the peers (and, without ``[gcs]``, to the ground station): signed MAVLink."""

    url: str = "udpout:127.0.0.1:15000"
    key_file: str = ""  # 32-byte signing key (`lif mavlink keygen`); required unless accept_unsigned
    link_id: int = 0  # MAVLink signing link id; 0 = the node's uav_index
    state_file: str = ""  # signing timestamp store; "" = none (restarts rely on the Unix clock)
    accept_unsigned: bool = False

    def __post_init__(self) -> None:
        _check_url(self.url, "radio.url")
        _check(0 <= self.link_id <= 255, "radio.link_id", f"must be in 0..255, got {self.link_id}")


@dataclass(frozen=True)
class GcsConfig:
    """Where fused results go; ``url = ""`` sends them on the radio link."""

    url: str = ""

    def __post_init__(self) -> None:
        _check_url(self.url, "gcs.url", allow_empty=True)


@dataclass(frozen=True)
class TimingConfig:
    """Per-frame deadlines, all counted from the capture time."""

    deadline_ms: int = 250  # fuse with what has arrived by then
    request_wait_ms: int = 120  # wait this long for the peers' requests before answering
    match_tolerance_ms: int = 100  # a peer's frame within this of ours is the same instant
    max_age_ms: int = 1000  # older peer messages are dropped
    max_future_ms: int = 200  # peer messages stamped further ahead are dropped (clock error)
    frame_timeout_s: float = 0.0  # no frame for this long: exit; 0 = run until stopped

    def __post_init__(self) -> None:
        _check(self.deadline_ms > 0, "timing.deadline_ms", f"must be > 0, got {self.deadline_ms}")
        for name in ("request_wait_ms", "match_tolerance_ms", "max_age_ms", "max_future_ms", "frame_timeout_s"):
            _check(getattr(self, name) >= 0, f"timing.{name}", f"must be >= 0, got {getattr(self, name)}")
        _check(self.request_wait_ms <= self.deadline_ms, "timing.request_wait_ms",
               f"({self.request_wait_ms}) must not exceed timing.deadline_ms ({self.deadline_ms})")


def _check_exchange(x: ExchangeConfig) -> None:
    for name in ("phi", "request_threshold", "min_box_score", "min_centre_score"):
        _check(0.0 <= getattr(x, name) <= 1.0, f"exchange.{name}", f"must be in [0, 1], got {getattr(x, name)}")
    _check(x.request_factor >= 1, "exchange.request_factor", f"must be >= 1, got {x.request_factor}")
    _check(x.budget_bytes >= 0, "exchange.budget_bytes", f"must be >= 0 (0 = no limit), got {x.budget_bytes}")
    _check(x.ranking in RANKINGS, "exchange.ranking", f"must be one of {RANKINGS}, got {x.ranking!r}")
    _check(x.centre_box_radius_m >= 0.0, "exchange.centre_box_radius_m",
           f"must be >= 0 (0 = send every centre), got {x.centre_box_radius_m}")


@dataclass(frozen=True)
class EdgeConfig:
    """Everything ``lif edge`` needs."""

    node: NodeConfig = field(default_factory=NodeConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    gcs: GcsConfig = field(default_factory=GcsConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    exchange: ExchangeConfig = field(default_factory=ExchangeConfig)

    def __post_init__(self) -> None:
        _check_exchange(self.exchange)

    @property
    def link_id(self) -> int:
        """The signing link id in use: ``radio.link_id``, or the UAV index when it is 0."""
        return self.radio.link_id or self.node.uav_index


SECTIONS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(EdgeConfig))


# --- loading ------------------------------------------------------------------------------


def _section_types() -> dict[str, type]:
    return get_type_hints(EdgeConfig)


def _field_types(section: str) -> dict[str, Any]:
    return get_type_hints(_section_types()[section])


def parse_override_value(key: str, text: str) -> Any:
    """An override's text as the type of the field ``key`` (``"section.name"``); ConfigError if it is not."""
    section, _, name = key.partition(".")
    if section not in SECTIONS:
        raise ConfigError(f"override {key}: unknown table {section!r}; allowed: {', '.join(SECTIONS)}")
    hints = _field_types(section)
    if name not in hints:
        raise ConfigError(f"override {key}: unknown key; [{section}] has {', '.join(hints)}")
    t = hints[name]
    s = text.strip()
    try:
        if t is bool:
            low = s.lower()
            if low in ("true", "1", "yes", "on"):
                return True
            if low in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if t is int:
            return int(s)
        if t is float:
            return float(s)
        if t == tuple[str, ...]:
            if s.startswith("["):
                return tuple(coerce(tomllib.loads(f"v = {s}")["v"], t, key, ConfigError))
            return tuple(p.strip() for p in s.split(",") if p.strip())
    except (ValueError, tomllib.TOMLDecodeError):
        kind = "a list of strings (a,b or [\"a\", \"b\"])" if t == tuple[str, ...] else t.__name__
        raise ConfigError(f"override {key}={text!r}: must be {kind}") from None
    return text  # str: as given


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    """``["node.uav_index=2", ...]`` (the CLI's ``--set``) -> ``{"node.uav_index": "2"}``; ConfigError without ``=``."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r}: expected section.key=value")
        out[key.strip()] = value
    return out


def load_config(path: str | Path | None = None, overrides: Mapping[str, str] | None = None) -> EdgeConfig:
    """The config of a TOML file (None: the defaults) with dotted-key overrides applied on top.

    Raises ConfigError naming the file (or the override) and the key.
    """
    raw: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        raw = read_toml(path, "config file", ConfigError)
    for key, text in (overrides or {}).items():
        section, _, name = key.partition(".")
        value = parse_override_value(key, text)
        table = raw.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: {section} must be a table")
        table[name] = list(value) if isinstance(value, tuple) else value
    try:
        return build(EdgeConfig, raw, ConfigError)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


# --- writing ------------------------------------------------------------------------------


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch == "\\":
            out.append("\\\\")
        elif ch == '"':
            out.append('\\"')
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def config_to_toml(cfg: EdgeConfig) -> str:
    """The config as TOML that :func:`load_config` reads back to an equal config."""
    lines = ["# LIF edge node: effective configuration", ""]
    for sec in dataclasses.fields(cfg):
        lines.append(f"[{sec.name}]")
        obj = getattr(cfg, sec.name)
        for f in dataclasses.fields(obj):
            lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name))}")
        lines.append("")
    return "\n".join(lines)


def config_to_dict(cfg: EdgeConfig) -> dict[str, dict[str, Any]]:
    """Plain dict of the config (for the log's first line)."""
    return dataclasses.asdict(cfg)
