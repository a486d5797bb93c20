"""Edge node config (TOML + overrides, the shipped example) and the startup checks with their errors."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from uav3d_fakes import fake_scene_source

from edge.checks import (
    StartupError,
    check_camera,
    check_key,
    check_models,
    check_paths,
    run_startup_checks,
    wait_for_autopilot,
)
from edge.config import (
    ConfigError,
    EdgeConfig,
    config_to_toml,
    load_config,
    parse_override_value,
    parse_overrides,
)
from edge.exchange import ExchangeConfig
from edge.model_files import LIF_FORMAT_VERSION, SHIPPED_MODELS
from edge.pose.source import MavlinkPoseSource
from lifcore.box_coding import REG_CHANNELS
from lifcore.mavlink.secure_link import generate_key_file
from sim_link.synth import generate_dataset
from tests.net_helpers import free_udp_port as _free_udp_port

EXAMPLE = Path(__file__).resolve().parents[1] / "edge" / "deploy" / "edge.example.toml"


def _flat(cfg: EdgeConfig) -> dict[str, object]:
    return {f"{s}.{k}": v for s, table in dataclasses.asdict(cfg).items() for k, v in table.items()}


# --- config --------------------------------------------------------------------------------


def test_defaults_and_derived_values():
    cfg = load_config()
    assert cfg == EdgeConfig()
    assert cfg.node.system_id == 1 and cfg.models.encoder_path == SHIPPED_MODELS / "encoder.onnx"
    assert cfg.exchange == ExchangeConfig()  # the [exchange] table is edge.exchange's own dataclass
    assert cfg.link_id == 0 and load_config(None, {"node.uav_index": "3"}).link_id == 3
    assert load_config(None, {"node.uav_index": "3", "radio.link_id": "9"}).link_id == 9
    assert load_config(None, {"models.fusion": ""}).models.fusion_path is None


def test_example_lists_every_key_and_equals_the_defaults_where_it_says_so():
    raw = tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))
    listed = {f"{s}.{k}" for s, table in raw.items() for k in table}
    defaults = _flat(EdgeConfig())
    assert listed == set(defaults)
    marked = set()
    for line in EXAMPLE.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^(\w+) = .*\(default: (.*)\)\s*$", line)
        if m:
            marked.add(m.group(1))
    example = _flat(load_config(EXAMPLE))
    differ = {k for k in defaults if example[k] != defaults[k]}
    assert {k.split(".")[1] for k in differ} == marked  # every deployment value says so, and only those
    assert differ == {"node.log_path", "models.dir", "radio.key_file", "radio.state_file"}


def test_config_round_trips_through_toml(tmp_path):
    cfg = load_config(None, {"node.uav_index": "2", "camera.devices": "/dev/video0, 1,rtsp://h/x", "node.log_path":
                             'odd "path"\\with\ttab', "exchange.ranking": "objectness", "exchange.phi": "0.25",
                             "radio.accept_unsigned": "yes", "timing.frame_timeout_s": "1e-3"})
    p = tmp_path / "eff.toml"
    p.write_text(config_to_toml(cfg), encoding="utf-8")
    assert load_config(p) == cfg
    assert cfg.camera.devices == ("/dev/video0", "1", "rtsp://h/x") and cfg.radio.accept_unsigned is True


def test_overrides_are_parsed_to_the_field_type_and_win_over_the_file(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('[exchange]\nbudget_bytes = 900\n[camera]\nrate_hz = 3\n', encoding="utf-8")
    cfg = load_config(p, {"exchange.budget_bytes": "1500", "node.uav_index": "2"})
    assert cfg.exchange.budget_bytes == 1500 and cfg.node.uav_index == 2
    assert cfg.camera.rate_hz == 3.0 and isinstance(cfg.camera.rate_hz, float)  # an int where a float goes
    assert parse_override_value("camera.devices", '["a", "b,c"]') == ("a", "b,c")
    assert parse_override_value("camera.devices", "") == ()
    assert parse_override_value("radio.accept_unsigned", "Off") is False
    assert parse_overrides(["a.b=1", "c.d=x=y"]) == {"a.b": "1", "c.d": "x=y"}
    with pytest.raises(ConfigError, match=r"expected section\.key=value"):
        parse_overrides(["node.uav_index"])


@pytest.mark.parametrize(("text", "overrides", "message"), [
    ("[node]\nuav_idx = 1\n", {}, r"unknown key\(s\) node\.uav_idx; \[node\] has uav_index"),
    ("[nodes]\n", {}, r"unknown table\(s\) nodes"),
    ('[node]\nuav_index = "1"\n', {}, r"node\.uav_index must be int, got str '1'"),
    ("[node]\nuav_index = true\n", {}, r"node\.uav_index must be int, got bool"),
    ("[radio]\naccept_unsigned = 1\n", {}, r"radio\.accept_unsigned must be bool"),
    ("[camera]\ndevices = [1, 2]\n", {}, r"camera\.devices must be a list of strings"),
    ("[camera]\nrate_hz = nan\n", {}, r"camera\.rate_hz must be a finite number"),
    ("node = 3\n", {}, r"node must be a table"),
    ("[node]\nuav_index = 300\n", {}, r"node\.uav_index must be in 0\.\.253"),
    ('[camera]\nsource = "usb"\n', {}, r"camera\.source must be one of"),
    ('[autopilot]\nurl = "udp:14540"\n', {}, r"autopilot\.url: link URL 'udp:14540'"),
    ('[exchange]\nranking = "random"\n', {}, r"exchange\.ranking must be one of"),
    ("[timing]\nrequest_wait_ms = 300\n", {}, r"timing\.request_wait_ms \(300\) must not exceed"),
    ("", {"node.uav_index": "two"}, r"override node\.uav_index='two': must be int"),
    ("", {"exchange.budget": "1"}, r"override exchange\.budget: unknown key; \[exchange\] has phi"),
    ("", {"gpu.x": "1"}, r"override gpu\.x: unknown table"),
    ("", {"exchange.budget_bytes": "-1"}, r"exchange\.budget_bytes must be >= 0"),
    ("[node\n", {}, r"invalid TOML"),
])
def test_bad_configs_name_the_dotted_key(tmp_path, text, overrides, message):
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=message) as exc:
        load_config(p, overrides)
    if not str(exc.value).startswith("override"):  # an override's own error names the override, not the file
        assert str(p) in str(exc.value)


def test_missing_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"config file not found: .*nope\.toml"):
        load_config(tmp_path / "nope.toml")


# --- startup checks: models ---------------------------------------------------------------


GRID = {"x_min_m": -102.4, "x_max_m": 102.4, "y_min_m": -102.4, "y_max_m": 102.4, "cell_m": 1.6, "rows": 128,
        "cols": 128}


def _meta(role: str, **changes) -> dict:
    m = {"lif_version": LIF_FORMAT_VERSION, "role": role, "precision": "fp32", "bev_grid": GRID,
         "image_width_px": 400, "image_height_px": 224, "n_cameras": 5, "reg_channels": list(REG_CHANNELS)}
    if role == "fusion":
        m.update(variant="full", use_vpe=True, use_bobev=True, bobev_layout="offset")
    m.update(changes)
    return m


def _write_onnx(path: Path, meta: dict) -> Path:
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    model = helper.make_model(graph)
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v if k == "lif_version" else json.dumps(v))
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def _models(tmp_path: Path, enc: dict | None = None, fus: dict | None = None) -> EdgeConfig:
    d = tmp_path / "models"
    _write_onnx(d / "encoder.onnx", enc or _meta("encoder"))
    _write_onnx(d / "fusion_full.onnx", fus or _meta("fusion"))
    return load_config(None, {"models.dir": str(d)})


def test_check_models_accepts_a_matching_pair_and_a_box_only_node(tmp_path):
    cfg = _models(tmp_path)
    lines = check_models(cfg)
    assert "400x224 px, BEV 128x128 at 1.6 m" in lines[0] and "fusion" in lines[1] and "full" in lines[1]
    box_only = dataclasses.replace(cfg, models=dataclasses.replace(cfg.models, fusion=""))
    assert "box-only" in check_models(box_only)[1]


@pytest.mark.parametrize(("enc", "fus", "what", "detail", "fix"), [
    (_meta("encoder", lif_version="0"), None, "encoder model", "LIF model format '0'", "lif export"),
    (_meta("fusion"), None, "encoder model", "is a 'fusion' model, not the encoder", "models.encoder"),
    (None, _meta("encoder"), "fusion model", "is a 'encoder' model, not the fusion", "models.fusion"),
    (None, _meta("fusion", bev_grid={**GRID, "rows": 64}), "fusion model", "bev_grid", "same `lif export`"),
    (None, _meta("fusion", image_width_px=320), "fusion model", "image_width_px = 320", "same `lif export`"),
    (_meta("encoder", n_cameras=4), None, "encoder model", "4 cameras", "lif export"),
    (_meta("encoder", reg_channels=["dx"]), None, "encoder model", "head channels ['dx']", "lif export"),
])
def test_check_models_failures(tmp_path, enc, fus, what, detail, fix):
    cfg = _models(tmp_path, enc, fus)
    with pytest.raises(StartupError) as exc:
        check_models(cfg)
    e = exc.value
    assert e.what == what and detail in e.detail and fix in e.fix
    assert "fix:" in str(e)


def test_check_models_missing_and_unreadable_files(tmp_path):
    cfg = load_config(None, {"models.dir": str(tmp_path / "none")})
    with pytest.raises(StartupError, match=r"encoder\.onnx not found \(no folder .*none\)") as exc:
        check_models(cfg)
    assert "models.dir" in exc.value.fix
    cfg = _models(tmp_path)
    (tmp_path / "models" / "fusion_full.onnx").write_bytes(b"not a model")
    with pytest.raises(StartupError, match="not a readable ONNX model") as exc:
        check_models(cfg)
    assert exc.value.what == "fusion model"
    _write_onnx(tmp_path / "models" / "fusion_full.onnx", {"producer": "someone else"})
    with pytest.raises(StartupError, match="no lif_version"):
        check_models(cfg)


# --- startup checks: key and paths --------------------------------------------------------


def _radio(**kw) -> EdgeConfig:
    return load_config(None, {f"radio.{k}": str(v) for k, v in kw.items()})


def test_check_key(tmp_path):
    key = tmp_path / "swarm.key"
    generate_key_file(key)
    assert "32 bytes" in check_key(_radio(key_file=key))[0]
    with pytest.raises(StartupError, match=r"radio\.key_file is not set") as exc:
        check_key(_radio())
    assert "lif mavlink keygen" in exc.value.fix
    assert "accept_unsigned = true" in check_key(_radio(accept_unsigned="true"))[0]
    with pytest.raises(StartupError, match="does not exist"):
        check_key(_radio(key_file=tmp_path / "none.key"))
    short = tmp_path / "short.key"
    short.write_bytes(b"0" * 16)
    short.chmod(0o600)
    with pytest.raises(StartupError, match="expected 64 hex characters or 32 raw bytes, got 16"):
        check_key(_radio(key_file=short))
    key.chmod(0o644)
    with pytest.raises(StartupError, match="group/others may access it") as exc:
        check_key(_radio(key_file=key))
    assert exc.value.fix == f"run `chmod 600 {key}`"
    with pytest.raises(StartupError, match="not a regular file"):
        check_key(_radio(key_file=tmp_path))


def test_check_key_unreadable(tmp_path, monkeypatch):
    key = tmp_path / "swarm.key"
    generate_key_file(key)
    if os.geteuid() != 0:
        key.chmod(0o000)  # really unreadable
    else:  # root reads any file: make the read fail as it would for another user
        def denied(self):
            raise PermissionError(13, "Permission denied", str(self))

        monkeypatch.setattr(Path, "read_bytes", denied)
    try:
        with pytest.raises(StartupError, match="cannot be read: Permission denied") as exc:
            check_key(_radio(key_file=key))
        assert "chown" in exc.value.fix
    finally:
        key.chmod(0o600)


def test_check_paths(tmp_path):
    ok = load_config(None, {"node.log_path": str(tmp_path / "f.jsonl"), "radio.state_file": str(tmp_path / "s")})
    assert len(check_paths(ok)) == 2
    bad = load_config(None, {"node.log_path": str(tmp_path / "no" / "f.jsonl")})
    with pytest.raises(StartupError, match="does not exist") as exc:
        check_paths(bad)
    assert "mkdir -p" in exc.value.fix
    assert check_paths(load_config()) == []


# --- startup checks: cameras --------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    generate_dataset(root, scenes=[1], n_frames=2, seed=3, image_size=(64, 36), scene_source=fake_scene_source,
                     progress=False)
    return root


def test_check_camera_replay(dataset, tmp_path):
    cfg = load_config(None, {"camera.dataset": str(dataset), "camera.scene": "1", "node.uav_index": "4"})
    assert "scene_0001 UAV 4 (2 frames)" in check_camera(cfg)[0]
    cases = [
        ({}, "camera.dataset is not set"),
        ({"camera.dataset": str(dataset)}, "camera.scene is not set"),
        ({"camera.dataset": str(tmp_path / "none"), "camera.scene": "1"}, "not a folder"),
        ({"camera.dataset": str(dataset), "camera.scene": "7"}, "scene '7' is not in the val split"),
        ({"camera.dataset": str(dataset), "camera.scene": "1", "camera.split": "train"}, "not in the train split"),
        ({"camera.dataset": str(dataset), "camera.scene": "1", "node.uav_index": "5"}, "UAV 5 is not in"),
    ]
    for overrides, message in cases:
        with pytest.raises(StartupError, match=message) as exc:
            check_camera(load_config(None, overrides))
        assert exc.value.what == "camera"


def test_check_camera_opencv(tmp_path):
    import cv2

    video = str(tmp_path / "v.avi")
    vw = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for _ in range(3):
        vw.write(np.zeros((24, 32, 3), np.uint8))
    vw.release()
    base = {"camera.source": "opencv"}
    assert "opencv" in check_camera(load_config(None, {**base, "camera.devices": ",".join([video] * 5)}))[0]
    with pytest.raises(StartupError, match="lists 2 devices; the node needs 5"):
        check_camera(load_config(None, {**base, "camera.devices": f"{video},{video}"}))
    missing = str(tmp_path / "gone.avi")
    with pytest.raises(StartupError, match=r"gone\.avi") as exc:
        check_camera(load_config(None, {**base, "camera.devices": ",".join([video] * 4 + [missing])}))
    assert "camera.devices" in exc.value.fix
    with pytest.raises(StartupError, match="calibration file not found") as exc:
        check_camera(load_config(None, {**base, "camera.devices": ",".join([video] * 5),
                                        "camera.calibration": str(tmp_path / "rig.toml")}))
    assert exc.value.what == "camera calibration"


# --- startup checks: autopilot and all together -------------------------------------------


def test_wait_for_autopilot_silent_on_a_free_port():
    import time

    url = f"udpin:127.0.0.1:{_free_udp_port()}"
    src = MavlinkPoseSource.open(url)
    try:
        t0 = time.monotonic()
        with pytest.raises(StartupError) as exc:
            wait_for_autopilot(src, 0.3, url)
        assert 0.25 < time.monotonic() - t0 < 1.5
    finally:
        src.close()
    assert exc.value.what == "autopilot"
    assert f"autopilot silent for 0.3 s on {url}: no HEARTBEAT" in exc.value.detail
    assert "autopilot.url" in exc.value.fix


def test_wait_for_autopilot_with_a_replay_vehicle():
    from lifcore.transforms import make_transform
    from sim_link.replay.swarm import ReplaySwarm, UavTrack
    from sim_link.replay.trajectory import Trajectory

    poses = np.stack([make_transform(np.eye(3), [k, 0.0, 65.0]) for k in range(3)])
    port = _free_udp_port()
    src = MavlinkPoseSource.open(f"udpin:127.0.0.1:{port}")
    swarm = ReplaySwarm([UavTrack(0, Trajectory(np.arange(3) * 500_000, poses), (0, 1, 2))], base_port=port)
    swarm.start(3.0)
    try:
        line = wait_for_autopilot(src, 3.0, "test-link")
        src.start()  # with the thread running the check only watches
        assert "autopilot system 1" in wait_for_autopilot(src, 1.0)
    finally:
        src.close()
        swarm.close()
    assert "autopilot system 1 (MAV_AUTOPILOT 12) on test-link: pose telemetry in" in line


def test_run_startup_checks_reports_what_it_checked(tmp_path, dataset):
    cfg = _models(tmp_path)
    key = tmp_path / "swarm.key"
    generate_key_file(key)
    cfg = load_config(None, {"models.dir": cfg.models.dir, "radio.key_file": str(key),
                             "radio.state_file": str(tmp_path / "sign.state"), "camera.dataset": str(dataset),
                             "camera.scene": "scene_0001"})
    lines = run_startup_checks(cfg)
    assert [ln.split()[0] for ln in lines] == ["encoder", "fusion", "signing", "signing", "camera"]
    with pytest.raises(StartupError, match=r"radio\.key_file is not set"):
        run_startup_checks(dataclasses.replace(cfg, radio=dataclasses.replace(cfg.radio, key_file="")))
