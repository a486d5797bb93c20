"""UAV3D detection metrics: the nuScenes procedure for the class ``car`` (numpy only).

DESIGN §5: match by 2D centre distance at {0.5, 1, 2, 4} m; AP per threshold with
precision interpolated on 101 recall points, ``min_recall`` = ``min_precision`` = 0.1;
mAP = mean over thresholds; TP errors at 2 m: ATE (centre distance, m), ASE
(1 − IoU of aligned boxes), AOE (smallest yaw difference, rad);
NDS = [5·mAP + Σ(1 − min(1, err))] / 8 over (ATE, ASE, AOE) — the velocity and
attribute terms are dropped, which reproduces the published UAV3D rows.

The functions mirror the devkit's ``nuscenes/eval/detection/algo.py``
(``accumulate``, ``calc_ap``, ``calc_tp``) step for step — including its order of
predictions (by score, ties broken by the later box first) and its first-minimum GT
match — so the same boxes give the same numbers to 1e-6
(``tests/test_metrics_devkit.py`` checks it against the devkit itself).

Inputs are plain arrays keyed by sample: ``gt[key] = (N, 7)`` boxes and
``pred[key] = ((M, 7) boxes, (M,) scores)``, all of one key in one frame. Every
metric here is invariant to translation, rotation and mirroring of that frame, so
world, BEV and CARLA-file frames give the same numbers; range filtering happens
before (:func:`in_bev_range`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lifcore.boxes import BOX_DIM, YAW, H, L, W, as_boxes

F64 = NDArray[np.float64]
N_RECALL = 101


@dataclass(frozen=True)
class DetectionConfig:
    """The UAV3D protocol (DESIGN §5); change only with a reason in the README."""

    dist_ths_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp_m: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    bev_half_range_m: float = 102.4

    def __post_init__(self) -> None:
        if self.dist_th_tp_m not in self.dist_ths_m:
            raise ValueError(f"dist_th_tp_m={self.dist_th_tp_m} must be one of dist_ths_m={self.dist_ths_m}")
        if not (0.0 <= self.min_recall < 1.0 and 0.0 <= self.min_precision < 1.0):
            raise ValueError("min_recall and min_precision must be in [0, 1)")


@dataclass(frozen=True)
class MetricCurve:
    """One threshold's curves on the 101 recall points (the devkit's DetectionMetricData)."""

    recall: F64
    precision: F64
    confidence: F64
    trans_err: F64
    scale_err: F64
    orient_err: F64

    @property
    def max_recall_ind(self) -> int:
        """Index of the last recall point reached by any prediction (0 if none)."""
        nz = np.nonzero(self.confidence)[0]
        return int(nz[-1]) if len(nz) else 0


@dataclass(frozen=True)
class DetectionResult:
    """Headline numbers; :meth:`as_dict` gives the keys of ``lif eval --json``."""

    ap_by_threshold: dict[float, float]
    mATE: float
    mASE: float
    mAOE: float
    n_gt: int
    n_pred: int
    curves: dict[float, MetricCurve] = field(repr=False, compare=False, default_factory=dict)

    @property
    def mAP(self) -> float:
        return float(np.mean(list(self.ap_by_threshold.values())))

    @property
    def NDS(self) -> float:
        return nds(self.mAP, self.mATE, self.mASE, self.mAOE)

    def as_dict(self) -> dict[str, float]:
        out = {"mAP": self.mAP, "NDS": self.NDS, "mATE": self.mATE, "mASE": self.mASE, "mAOE": self.mAOE}
        for th, ap in self.ap_by_threshold.items():
            out[f"AP@{th:.1f}"] = ap
        return out


def nds(mAP: float, mATE: float, mASE: float, mAOE: float) -> float:
    """UAV3D's NDS: [5 mAP + (1 − min(1, mATE)) + (1 − min(1, mASE)) + (1 − min(1, mAOE))] / 8."""
    tp = sum(1.0 - min(1.0, e) for e in (mATE, mASE, mAOE))
    return (5.0 * mAP + tp) / 8.0


def in_bev_range(boxes: F64, origin_xy_m: F64, half_range_m: float = 102.4) -> NDArray[np.bool_]:
    """True for boxes whose centre lies within |x|, |y| < half_range of the ego's ground point."""
    d = np.abs(as_boxes(boxes)[:, :2] - np.asarray(origin_xy_m, dtype=np.float64)[:2])
    return np.all(d < half_range_m, axis=1)


def center_distance(gt: F64, pred: F64) -> F64:
    """2D centre distance (m) between each row of ``gt`` (N, 7) and one ``pred`` (7,)."""
    return np.linalg.norm(gt[:, :2] - pred[:2], axis=-1)


def scale_iou(gt: F64, pred: F64) -> float:
    """IoU of two boxes after aligning centres and headings (the devkit's scale_iou)."""
    a, b = gt[[W, L, H]], pred[[W, L, H]]
    inter = float(np.prod(np.minimum(a, b)))
    return inter / (float(np.prod(a)) + float(np.prod(b)) - inter)


def yaw_diff(gt_yaw_rad: float, pred_yaw_rad: float, period: float = 2 * np.pi) -> float:
    """Smallest absolute yaw difference (rad), as the devkit's angle_diff with a 2π period."""
    diff = (gt_yaw_rad - pred_yaw_rad + period / 2) % period - period / 2
    if diff > np.pi:
        diff = diff - 2 * np.pi
    return abs(diff)


def _cummean(x: F64) -> F64:
    if len(x) == 0:
        return np.ones(0)
    s = np.nancumsum(x.astype(float))
    n = np.cumsum(~np.isnan(x))
    return np.divide(s, n, out=np.zeros_like(s), where=n != 0)


def _no_predictions() -> MetricCurve:
    return MetricCurve(
        recall=np.linspace(0, 1, N_RECALL),
        precision=np.zeros(N_RECALL),
        confidence=np.zeros(N_RECALL),
        trans_err=np.ones(N_RECALL),
        scale_err=np.ones(N_RECALL),
        orient_err=np.ones(N_RECALL),
    )


def _yaw_of_quat_path(yaw: float) -> float:
    # the devkit measures yaw after a round trip through a quaternion (wrapped to (-pi, pi])
    return float(np.arctan2(np.sin(yaw), np.cos(yaw)))


def accumulate(
    gt: Mapping[str, F64], pred: Mapping[str, tuple[F64, F64]], dist_th_m: float
) -> MetricCurve:
    """Greedy matching at one centre-distance threshold; the devkit's ``accumulate``."""
    npos = sum(len(v) for v in gt.values())
    if npos == 0:
        return _no_predictions()

    keys, boxes, confs = [], [], []
    for key, (b, s) in pred.items():
        b = as_boxes(b)
        keys.extend([key] * len(b))
        boxes.extend(b)
        confs.extend(np.asarray(s, dtype=np.float64).tolist())
    # the devkit sorts (conf, index) ascending and reverses: ties go later-index first
    order = sorted(range(len(confs)), key=lambda i: (confs[i], i))[::-1]

    taken: dict[str, NDArray[np.bool_]] = {k: np.zeros(len(v), dtype=bool) for k, v in gt.items()}
    tp: list[float] = []
    fp: list[float] = []
    conf: list[float] = []
    trans, scale, orient, mconf = [], [], [], []
    for i in order:
        key, p = keys[i], boxes[i]
        g = gt.get(key)
        if g is None or len(g) == 0:
            tp.append(0.0)
            fp.append(1.0)
            conf.append(confs[i])
            continue
        d = center_distance(g, p)
        d = np.where(taken[key], np.inf, d)
        j = int(np.argmin(d))  # first minimum, like the devkit's strict '<' scan
        if d[j] < dist_th_m:
            taken[key][j] = True
            tp.append(1.0)
            fp.append(0.0)
            conf.append(confs[i])
            trans.append(float(d[j]))
            scale.append(1.0 - scale_iou(g[j], p))
            orient.append(yaw_diff(_yaw_of_quat_path(g[j, YAW]), _yaw_of_quat_path(p[YAW])))
            mconf.append(confs[i])
        else:
            tp.append(0.0)
            fp.append(1.0)
            conf.append(confs[i])

    if not trans:
        return _no_predictions()

    tp_c = np.cumsum(tp).astype(float)
    fp_c = np.cumsum(fp).astype(float)
    conf_a = np.array(conf)
    prec = tp_c / (fp_c + tp_c)
    rec = tp_c / float(npos)
    rec_interp = np.linspace(0, 1, N_RECALL)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf_a = np.interp(rec_interp, rec, conf_a, right=0)

    mconf_a = np.array(mconf)

    def interp_err(values: list[float]) -> F64:
        tmp = _cummean(np.array(values))
        return np.interp(conf_a[::-1], mconf_a[::-1], tmp[::-1])[::-1]

    return MetricCurve(
        recall=rec_interp,
        precision=prec,
        confidence=conf_a,
        trans_err=interp_err(trans),
        scale_err=interp_err(scale),
        orient_err=interp_err(orient),
    )


def calc_ap(curve: MetricCurve, min_recall: float, min_precision: float) -> float:
    """Area under the precision-recall curve above the minimum recall and precision."""
    prec = np.copy(curve.precision)[round(100 * min_recall) + 1 :]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(curve: MetricCurve, min_recall: float, metric: str) -> float:
    """Mean TP error over the recall range reached; 1.0 when recall never passes min_recall."""
    first = round(100 * min_recall) + 1
    last = curve.max_recall_ind
    if last < first:
        return 1.0
    return float(np.mean(getattr(curve, metric)[first : last + 1]))


def evaluate(
    gt: Mapping[str, F64], pred: Mapping[str, tuple[F64, F64]], config: DetectionConfig | None = None
) -> DetectionResult:
    """The UAV3D numbers for already range-filtered boxes of one class.

    Raises ValueError when a sample has more than ``max_boxes_per_sample``
    predictions or a prediction key has no ground-truth entry (a submission for
    another split is a mistake, not zero boxes).
    """
    cfg = config or DetectionConfig()
    for key, (b, s) in pred.items():
        if key not in gt:
            raise ValueError(f"prediction for sample {key!r} has no ground truth (wrong split or key scheme?)")
        if len(b) > cfg.max_boxes_per_sample:
            raise ValueError(f"sample {key!r} has {len(b)} predictions; the limit is {cfg.max_boxes_per_sample}")
        if len(b) != len(s):
            raise ValueError(f"sample {key!r}: {len(b)} boxes but {len(s)} scores")
    gt_c = {k: as_boxes(v) if len(v) else np.zeros((0, BOX_DIM)) for k, v in gt.items()}
    curves = {th: accumulate(gt_c, pred, th) for th in cfg.dist_ths_m}
    aps = {th: calc_ap(c, cfg.min_recall, cfg.min_precision) for th, c in curves.items()}
    tp_curve = curves[cfg.dist_th_tp_m]
    return DetectionResult(
        ap_by_threshold=aps,
        mATE=calc_tp(tp_curve, cfg.min_recall, "trans_err"),
        mASE=calc_tp(tp_curve, cfg.min_recall, "scale_err"),
        mAOE=calc_tp(tp_curve, cfg.min_recall, "orient_err"),
        n_gt=sum(len(v) for v in gt_c.values()),
        n_pred=sum(len(b) for b, _ in pred.values()),
        curves=curves,
    )


def mean_over_egos(results: list[DetectionResult]) -> dict[str, float]:
    """Mean of each headline number over egos (every UAV in turn as the ego)."""
    if not results:
        raise ValueError("no results to average")
    dicts = [r.as_dict() for r in results]
    return {k: float(np.mean([d[k] for d in dicts])) for k in dicts[0]}


MAX_BOXES = DetectionConfig.max_boxes_per_sample  # the protocol's cap on predictions per sample
EgoKey = tuple[str, int, int]  # (scene name, frame index, ego UAV index)


def protocol_view(boxes: F64, scores: F64, origin_xy_m: F64) -> tuple[F64, F64]:
    """What the protocol scores of one ego's prediction: inside the ego's range, at most 500, best first."""
    m = in_bev_range(boxes, origin_xy_m) if len(boxes) else np.zeros(0, bool)
    boxes, scores = boxes[m], scores[m]
    top = np.argsort(-scores, kind="stable")[:MAX_BOXES]
    return boxes[top], scores[top]


def score_by_ego(gts: dict[EgoKey, F64], preds: dict[EgoKey, tuple[F64, F64]], n_uavs: int) -> dict[str, float]:
    """The UAV3D numbers with each UAV in turn as the ego, averaged over egos (egos without frames skipped)."""
    per_ego = []
    for ego in range(n_uavs):
        keys = [k for k in preds if k[2] == ego]
        if keys:
            per_ego.append(evaluate({f"{k[0]}/{k[1]}": gts[k] for k in keys},
                                    {f"{k[0]}/{k[1]}": preds[k] for k in keys}))
    return mean_over_egos(per_ego)
