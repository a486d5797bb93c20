"""``lif eval``: score a submission against a UAV3D-format dataset with the UAV3D protocol.

    lif eval --pred PRED.json --dataset DIR [--split val] [--json OUT.json]

The ground truth of each evaluated key is the sample's boxes within ±102.4 m of
that key's ego UAV (and |z| < 10 m); predictions outside that square are dropped
as the devkit drops them. Only samples present in the submission are scored; the
printout says how many of the split that is.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lif.errors import CliError


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", required=True, type=Path, help="nuScenes-format submission JSON")
    parser.add_argument("--dataset", required=True, type=Path, help="UAV3D-layout dataset folder")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--json", type=Path, default=None, help="also write the metrics to this JSON file")
    parser.set_defaults(func=_cmd_eval)


def ground_truth_for(sample, ego: int) -> np.ndarray:
    """GT boxes (world) of a sample in the range of UAV ``ego`` (UAV3D's filter)."""
    from lifcore.carla import gt_in_range_mask

    b = sample.boxes_world
    return b[gt_in_range_mask(b[:, :3] - sample.uavs[ego].ground_point_world)]


def evaluate_submission(pred: dict, dataset_root: Path, split: str) -> dict:
    """Metrics of a read submission: per ego and their mean (``mean`` has the lif eval keys)."""
    from lifcore.metrics.detection import evaluate, in_bev_range, mean_over_egos
    from lifcore.metrics.submission import parse_key
    from lifcore.uav3d.reader import Uav3dDataset

    ds = Uav3dDataset(dataset_root, split)
    index = {tok: i for i, tok in enumerate(ds.sample_tokens)}
    by_ego: dict[int, tuple[dict, dict]] = {}
    samples: dict[str, object] = {}
    for key, (boxes, scores) in pred.items():
        token, ego = parse_key(key)
        if token not in index:
            raise CliError(f"sample {token!r} (key {key!r}) is not in the {split} split of {dataset_root}")
        if token not in samples:
            samples[token] = ds[index[token]]
        sample = samples[token]
        if ego >= len(sample.uavs):
            raise CliError(f"key {key!r}: the sample has {len(sample.uavs)} UAVs")
        gt, pr = by_ego.setdefault(ego, ({}, {}))
        gt[key] = ground_truth_for(sample, ego)
        keep = in_bev_range(boxes, sample.uavs[ego].ground_point_world[:2]) if len(boxes) else np.zeros(0, bool)
        pr[key] = (boxes[keep], scores[keep])
    if not by_ego:
        raise CliError("the submission has no results")
    per_ego = {ego: evaluate(gt, pr) for ego, (gt, pr) in sorted(by_ego.items())}
    return {
        "mean": mean_over_egos(list(per_ego.values())),
        "per_ego": {f"uav{e}": r.as_dict() for e, r in per_ego.items()},
        "samples_evaluated": len(samples),
        "samples_in_split": len(ds),
        "gt_boxes": sum(r.n_gt for r in per_ego.values()),
        "pred_boxes": sum(r.n_pred for r in per_ego.values()),
    }


def format_table(result: dict) -> str:
    """The printed table: one row per ego and the mean."""
    cols = ["mAP", "NDS", "mATE", "mASE", "mAOE", "AP@0.5", "AP@1.0", "AP@2.0", "AP@4.0"]
    lines = [f"{'ego':<6}" + "".join(f"{c:>9}" for c in cols)]
    for ego, d in result["per_ego"].items():
        lines.append(f"{ego:<6}" + "".join(f"{d[c]:>9.4f}" for c in cols))
    if len(result["per_ego"]) > 1:
        lines.append(f"{'mean':<6}" + "".join(f"{result['mean'][c]:>9.4f}" for c in cols))
    lines.append(
        f"{result['samples_evaluated']} of {result['samples_in_split']} samples, "
        f"{result['gt_boxes']} GT boxes, {result['pred_boxes']} predictions in range"
    )
    return "\n".join(lines)


def _cmd_eval(args: argparse.Namespace) -> int:
    from lifcore.metrics.submission import read_submission

    try:
        pred = read_submission(args.pred)
        result = evaluate_submission(pred, args.dataset, args.split)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    print(format_table(result))
    if args.json:
        args.json.write_text(json.dumps(result["mean"], indent=2), encoding="utf-8")
    return 0
