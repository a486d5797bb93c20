"""Three edge nodes on loopback: replay autopilots -> nodes -> radio emulator -> peers and a ground station.

Real sockets, real signed MAVLink, the shipped ONNX models on rendered synthetic frames. The
fused results must differ from the single-agent ones and carry cars only a peer saw; forged,
unsigned and malformed packets must be counted and change nothing.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from edge.config import load_config
from edge.run import NodeRunner
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink
from lifcore.mavlink.secure_link import SecureLink, generate_key_file, load_key
from lifcore.mavlink.transport import UdpTransport
from lifcore.uav3d.reader import Uav3dDataset
from sim_link.radio.emulator import RadioEmulator
from sim_link.replay.swarm import ReplaySwarm, tracks_from_samples
from sim_link.synth import generate_dataset
from tests.net_helpers import free_base_port as _free_base_port

N_NODES = 3


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("loopback") / "ds"
    generate_dataset(root, scenes=[1], n_frames=3, seed=0, image_size=(400, 225), progress=False)
    return root


def _gcs_receive(link: SecureLink, until: float, got: list) -> None:
    while time.monotonic() < until:  # bounded by until
        for m in link.recv(0.05):
            got.append(m)


@pytest.mark.slow
def test_nodes_fuse_their_peers_boxes_over_the_radio(dataset, tmp_path):
    key_file = tmp_path / "swarm.key"
    generate_key_file(key_file)
    samples = list(Uav3dDataset(dataset, "val"))
    tracks = tracks_from_samples(samples)[:N_NODES]
    ap_base = _free_base_port(N_NODES)
    radio = RadioEmulator([f"uav{u}" for u in range(N_NODES)] + ["gcs"])
    radio.start(60.0)
    runners = []
    for u in range(N_NODES):
        cfg = load_config(None, {
            "node.uav_index": str(u), "node.status_period_s": "0.5", "models.threads": "1",
            "autopilot.url": f"udpin:127.0.0.1:{ap_base + u}", "autopilot.silent_timeout_s": "20",
            "camera.dataset": str(dataset), "camera.split": "val", "camera.scene": "1",
            "radio.url": f"udpout:127.0.0.1:{radio.ports[u]}", "radio.key_file": str(key_file),
            "timing.request_wait_ms": "400", "timing.deadline_ms": "800", "timing.max_age_ms": "3000",
        })
        runners.append(NodeRunner(cfg, log=lambda line: None))
    gcs = SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", radio.ports[N_NODES])), load_key(key_file),
                     200, 255, 190)
    gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0))  # the emulator learns the GCS address
    errors: list[BaseException] = []

    def serve(r: NodeRunner) -> None:
        try:
            r.start()
            r.run(duration_s=12.0, max_frames=len(samples))
        except BaseException as exc:  # surfaced by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=serve, args=(r,), daemon=True) for r in runners]
    for t in threads:
        t.start()
    time.sleep(3.0)  # models loaded, sockets bound: then the autopilots start
    replay = ReplaySwarm(tracks, base_port=ap_base, speed=0.5)
    replay.start(replay.playback_s + 6.0)
    got: list = []
    _gcs_receive(gcs, time.monotonic() + 2.0, got)
    # a forged, an unsigned and a malformed packet into node 0's radio port, while it runs
    forged = SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", radio.ports[N_NODES])), bytes(32), 7, 9, 191)
    box = codec.encode_boxes_3d(np.array([[1.0, 2.0, 0.8, 4.5, 1.9, 1.6, 0.0]]), [0.9], (0.0, 0.0), 1, 1)[0]
    forged.send(box)
    gcs.transport.send(bytes(box.pack(new_mavlink(9, 191))))  # unsigned
    gcs.transport.send(b"\xfd\x09garbage-not-mavlink")
    _gcs_receive(gcs, time.monotonic() + 12.0, got)
    for t in threads:
        t.join(timeout=20.0)
    replay.close()
    radio.close()
    assert not errors, errors
    try:
        histories = [list(r.node.history) for r in runners]
        for u, h in enumerate(histories):
            assert h, f"node {u} processed no frame"
            fused = [r for r in h if r.method == "lif" and r.peers and r.peer_boxes > 0]
            assert fused, f"node {u} never fused a peer's boxes: {[(r.method, r.peers) for r in h]}"
            assert any(len(r.fused_scores) != len(r.single_scores) or not np.allclose(
                np.sort(r.fused_scores), np.sort(r.single_scores)) for r in fused)
        # a car only a peer saw: a confident fused box near a peer's box, far from all of the ego's own
        carried = 0
        for u, h in enumerate(histories):
            for rec in h:
                peer_boxes = [p.single_boxes_world[p.single_scores >= 0.3] for v, hv in enumerate(histories)
                              if v != u for p in hv if p.frame_index == rec.frame_index]
                if not peer_boxes or rec.method != "lif":
                    continue
                pb = np.concatenate(peer_boxes)
                own = rec.single_boxes_world[rec.single_scores >= 0.1]
                for b in rec.fused_boxes_world[rec.fused_scores >= 0.3]:
                    near_peer = len(pb) and np.hypot(*(pb[:, :2] - b[:2]).T).min() < 1.0
                    far_own = not len(own) or np.hypot(*(own[:, :2] - b[:2]).T).min() > 3.0
                    carried += bool(near_peer and far_own)
        assert carried > 0, "no fused box carries a car that only a peer saw"
        # the ground station got every node's fused boxes and status
        fused_from = {m.get_srcSystem() for m in got if m.get_type() == "LIF_FUSED_BOXES"}
        status_from = {m.get_srcSystem() for m in got if m.get_type() == "LIF_NODE_STATUS"}
        assert fused_from == status_from == {u + 1 for u in range(N_NODES)}
        # the forged frame (wrong key) and the garbage were counted by every node and kept nothing
        for r in runners:
            c = r.node.link.counters()
            assert c["bad_signature"] >= 1 and c["unsigned"] >= 1 and c["malformed"] >= 1, c
            assert 9 not in r.node.inbox.counters and all(9 not in rec.peers for rec in r.node.history)
    finally:
        for r in runners:
            r.close()
        gcs.close()
        forged.close()


def test_heterogeneous_swarm_runs_without_torch(dataset):
    """Five UAVs with five different detectors (FP32, INT8, LIF base, VPE only, a box-only adapter) fuse,
    in a process where torch cannot be imported."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['torch'] = None\n"
            "from lif.cli import main\n"
            f"raise SystemExit(main(['edge', 'swarm', '--dataset', {str(dataset)!r}, '--frames', '2',"
            "'--uavs', 'full,full-int8,bobev,vpe-int8,boxes-int8']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {c[1]: c for c in (line.split() for line in r.stdout.splitlines()) if len(c) == 8 and c[0].isdigit()}
    assert set(rows) == {"full", "full-int8", "bobev", "vpe-int8", "boxes-int8"}
    assert "swarm" in r.stdout
    for spec, cols in rows.items():
        assert float(cols[-1]) > 0, f"{spec} received no peer boxes"  # peer boxes per frame
