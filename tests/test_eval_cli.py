"""lif eval: submissions in the dataset's conventions, per-ego keys, the JSON keys other tools read."""

import json

import numpy as np
import pytest
from uav3d_fakes import fake_scene_source

from lif.cli import main
from lifcore.metrics.submission import ego_key, parse_key, read_submission, write_submission
from lifcore.uav3d.reader import Uav3dDataset
from sim_link.synth import generate_dataset

KEYS = {"mAP", "NDS", "mATE", "mASE", "mAOE", "AP@0.5", "AP@1.0", "AP@2.0", "AP@4.0"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    generate_dataset(root, scenes=2, n_frames=3, seed=1, image_size=(64, 36), scene_source=fake_scene_source,
                     progress=False)
    return root


def _gt_submission(ds, egos, jitter=0.0, rng=None):
    out = {}
    for s in ds:
        for e in egos:
            b = s.boxes_world.copy()
            if jitter:
                b[:, :2] += rng.normal(0, jitter, (len(b), 2))
            key = s.token if egos == [0] else ego_key(s.token, e)
            out[key] = (b, np.linspace(0.9, 0.5, len(b)))
    return out


def test_submission_round_trip_in_table_conventions(dataset, tmp_path):
    ds = Uav3dDataset(dataset, "val")
    sub = _gt_submission(ds, [0])
    write_submission(tmp_path / "p.json", sub)
    back = read_submission(tmp_path / "p.json")
    for k, (b, s) in sub.items():
        assert np.allclose(back[k][0][:, :6], b[:, :6], atol=1e-9)
        assert np.allclose(np.cos(back[k][0][:, 6] - b[:, 6]), 1.0)
        assert np.allclose(back[k][1], s)
    rec = json.loads((tmp_path / "p.json").read_text())["results"][ds.sample_tokens[0]][0]
    assert set(rec) >= {"sample_token", "translation", "size", "rotation", "detection_name", "detection_score"}
    assert parse_key("abc") == ("abc", 0) and parse_key(ego_key("abc", 3)) == ("abc", 3)


def test_perfect_predictions_score_one_and_json_has_the_keys(dataset, tmp_path, capsys):
    ds = Uav3dDataset(dataset, "val")
    write_submission(tmp_path / "p.json", _gt_submission(ds, [0]))
    rc = main(["eval", "--pred", str(tmp_path / "p.json"), "--dataset", str(dataset),
               "--json", str(tmp_path / "m.json")])
    assert rc == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert set(m) == KEYS
    assert m["mAP"] == pytest.approx(1.0) and m["NDS"] == pytest.approx(1.0)
    assert "mAP" in capsys.readouterr().out


def test_every_uav_as_ego_gives_the_mean(dataset, tmp_path, capsys):
    ds = Uav3dDataset(dataset, "val")
    rng = np.random.default_rng(0)
    write_submission(tmp_path / "p.json", _gt_submission(ds, list(range(5)), jitter=0.7, rng=rng))
    assert main(["eval", "--pred", str(tmp_path / "p.json"), "--dataset", str(dataset), "--json",
                 str(tmp_path / "m.json")]) == 0
    out = capsys.readouterr().out
    assert "uav4" in out and "mean" in out
    m = json.loads((tmp_path / "m.json").read_text())
    assert 0.0 < m["AP@0.5"] < m["AP@4.0"] <= 1.0


def test_unknown_sample_is_a_clear_error(dataset, tmp_path, capsys):
    write_submission(tmp_path / "p.json", {"nope": (np.zeros((0, 7)), np.zeros(0))})
    assert main(["eval", "--pred", str(tmp_path / "p.json"), "--dataset", str(dataset)]) == 2
    assert "'nope'" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{")
    assert main(["eval", "--pred", str(tmp_path / "bad.json"), "--dataset", str(dataset)]) == 2
    assert "invalid JSON" in capsys.readouterr().err
