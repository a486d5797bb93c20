"""Uncertainty-driven exchange (DESIGN §2 step 5): what a UAV asks for and what it answers.

Pure functions (numpy and :mod:`lifcore` only). Frames: *world* = local ENU metres; a node's
*BEV frame* has the world's axes with its origin at the node's ground point; times are µs on
the swarm's synchronised clock.

* :func:`build_request` -- the ego's uncertainty U = 1 - |S - φ| and the LIF_UNCERTAINTY_REQUEST
  that tells its peers, as a coarse binary mask, where U exceeds ``request_threshold``.
* :func:`select_answer` -- which of a peer's own boxes and projected 2D centres it sends back,
  ranked by R_ij = U_i ⊙ (1 - U_j) (``"uncertainty"``; U_i known only as the requester's mask)
  or by its own score (``"objectness"``, the Where2comm baseline), within the link budget. Taking the
  longest ranked prefix that fits the budget is the same as choosing the demand threshold on R_ij that meets
  it (DESIGN §2 step 5), and it makes a larger budget never send fewer items.
* :func:`answer_messages` -- the selection as MAVLink messages (:func:`lifcore.mavlink.codec.encode_frame`).

Request grid orientation (checked by the tests): :class:`lifcore.bev_grid.BevGrid` maps row <-> y
(row 0 at ``y_min``, growing with +y) and column <-> x; the request grid is centred on the sender's
origin with rows along +y and columns along +x (:func:`lifcore.mavlink.codec.request_cells_at`).
Both run the same way, so the coarse mask is sent unflipped; a BEV grid that is not centred on
the origin is placed into a centred request grid, padded with clear cells (we do not ask about
what our own head cannot use).

Confident-empty cells are **not** sent, even with budget to spare (DESIGN §2 step 5 mentions
them): our MAVLink dialect has no message for them, and the fusion network has no input channel
to write them into (VPE and BoBEV carry only positive detections), so they would cost bytes and
change nothing.

Sending nothing at all: when the budget left cannot hold even the empty LIF_BOXES_3D packet,
:func:`select_answer` returns an empty selection with ``wire_bytes == 0`` and
:func:`answer_messages` returns ``[]``; peers then cannot tell this frame from a lost one (their
inbox simply has no frame of ours near their capture time, which the fusion handles as "no
messages").
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge.results import FrameResults
from lifcore.bev_grid import BevGrid
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink
from lifcore.mavlink.sizes import SIGNATURE_B, frame_wire_bytes
from lifcore.raster import uncertainty

F64 = NDArray[np.float64]

RANKING_UNCERTAINTY = "uncertainty"
RANKING_OBJECTNESS = "objectness"
RANKING_FALLBACK = "objectness_fallback"  # "uncertainty" configured, but no request was heard this frame
RANKINGS = (RANKING_UNCERTAINTY, RANKING_OBJECTNESS)

# the most records one frame can carry (codec.encode_frame refuses more than 255 parts)
MAX_FRAME_BOXES = codec.MAX_PARTS * codec.MAX_BOXES_PER_PACKET
MAX_FRAME_CENTRES = codec.MAX_PARTS * codec.MAX_CENTERS_PER_PACKET


@dataclass(frozen=True)
class ExchangeConfig:
    """How a node asks its peers and answers them (one per node; the ``[exchange]`` table of its config).

    ``budget_bytes`` bounds, per frame, the signed MAVLink wire bytes the node sends its peers
    (its request plus its answer); 0 means no limit.
    """

    phi: float = 0.15  # U = 1 - |S - phi|
    request_factor: int = 4  # one request cell = 4 x 4 BEV cells (6.4 m at 1.6 m cells)
    request_threshold: float = 0.5  # a request cell is marked when any of its cells has U above this
    budget_bytes: int = 0
    ranking: str = "uncertainty"  # or "objectness" (Where2comm-style: the peer's own score only)
    min_box_score: float = 0.2  # what is ever shared (stage 2 was trained on these thresholds)
    min_centre_score: float = 0.2
    # a projected 2D centre within this of a box the answer also sends is not sent (0: send every centre):
    # the box already says that a car is there, and where, to the codec's 2 cm
    centre_box_radius_m: float = 2.0


# --- the request -----------------------------------------------------------------------------------------------------

def _centred_axis(lo_m: float, hi_m: float, coarse_m: float, what: str) -> tuple[int, int]:
    """(first coarse index of the BEV grid inside the centred request grid, request cells along the axis)."""
    k_lo, k_hi = lo_m / coarse_m, hi_m / coarse_m
    if abs(k_lo - round(k_lo)) > 1e-6 or abs(k_hi - round(k_hi)) > 1e-6:
        raise ValueError(f"BEV {what} range [{lo_m}, {hi_m}) m is not aligned to the {coarse_m} m request cells "
                         "(the request grid is centred on the origin)")
    half = max(-round(k_lo), round(k_hi))
    return round(k_lo) + half, 2 * half


def request_mask(uncertainty_map: ArrayLike, grid: BevGrid, factor: int, threshold: float) -> NDArray[np.bool_]:
    """(H, W) ego uncertainty on ``grid`` -> the request's (rows, cols) mask, centred on the ego's BEV origin.

    Row r of the result covers y in [-rows/2 + r, -rows/2 + r + 1) x (cell_m * factor) metres of the BEV frame,
    column c likewise along x (the orientation of :func:`lifcore.mavlink.codec.request_cells_at`). A request cell
    is set if any BEV cell in it has U > ``threshold``. Raises ValueError if the map's shape is not
    ``grid.shape`` or the grid does not align with request cells.
    """
    u = np.asarray(uncertainty_map, dtype=np.float32)
    if u.shape != grid.shape:
        raise ValueError(f"uncertainty map has shape {u.shape}, the BEV grid is {grid.shape}")
    coarse = codec.coarse_mask(u, factor, threshold)  # coarse row r = BEV rows r*f..r*f+f-1: +y, as requested
    coarse_m = grid.cell_m * factor
    r0, rows = _centred_axis(grid.y_min_m, grid.y_max_m, coarse_m, "y")
    c0, cols = _centred_axis(grid.x_min_m, grid.x_max_m, coarse_m, "x")
    if (r0, c0, rows, cols) == (0, 0, *coarse.shape):
        return coarse
    out = np.zeros((rows, cols), dtype=bool)
    out[r0:r0 + coarse.shape[0], c0:c0 + coarse.shape[1]] = coarse
    return out


def build_request(heatmap: ArrayLike, grid: BevGrid, origin_xy_world_m: ArrayLike, t_capture_us: int,
                  frame_seq: int, cfg: ExchangeConfig) -> tuple[Any, NDArray[np.float32]]:
    """The ego's single-agent heatmap S (H, W) on ``grid`` -> (LIF_UNCERTAINTY_REQUEST message, U (H, W)).

    U = 1 - |S - φ|; the request marks the coarse cells (``cell_m * request_factor`` metres, grid centred
    on ``origin_xy_world_m``, the ego's BEV origin in world metres) where U > ``request_threshold``.
    ``t_capture_us``/``frame_seq`` are the ego frame's. Raises ValueError for a heatmap that does not match
    the grid or a request that does not fit the message.
    """
    u = uncertainty(heatmap, cfg.phi)
    mask = request_mask(u, grid, cfg.request_factor, cfg.request_threshold)
    msg = codec.encode_uncertainty_request(mask, grid.cell_m * cfg.request_factor, origin_xy_world_m, t_capture_us,
                                           frame_seq, threshold=cfg.request_threshold)
    return msg, u


def message_wire_bytes(msgs: Sequence[Any], signed: bool = True) -> int:
    """Bytes the messages take on the wire as MAVLink 2 frames (signature included if ``signed``)."""
    mav = new_mavlink(1)
    return sum(len(m.pack(mav)) + (SIGNATURE_B if signed else 0) for m in msgs)


def budget_left(cfg: ExchangeConfig, sent_bytes: int) -> int | None:
    """What the answer may still spend this frame after ``sent_bytes`` (e.g. the request); None = no limit."""
    return None if cfg.budget_bytes <= 0 else int(cfg.budget_bytes) - int(sent_bytes)


# --- the answer ------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Selection:
    """What a node answers in one frame: indices into its :class:`~edge.results.FrameResults`, in sending order.

    ``wire_bytes``: signed MAVLink 2 bytes of the answer as :func:`lifcore.mavlink.sizes.frame_wire_bytes`
    counts them (exact whenever the last record's score code is non-zero, i.e. for every score >= 16/255; an
    upper bound otherwise); 0 means nothing is sent at all. ``ranking``: ``"uncertainty"``, ``"objectness"``
    or ``"objectness_fallback"`` (uncertainty configured, no request heard). ``requests_used``: requests
    that entered the ranking.
    """

    box_indices: tuple[int, ...]
    centre_indices: tuple[int, ...]
    wire_bytes: int
    ranking: str
    requests_used: int
    skipped_out_of_range: int = 0  # candidates the codec cannot carry (offset, z, size, NaN)

    @property
    def n_items(self) -> int:
        return len(self.box_indices) + len(self.centre_indices)

    @property
    def sends(self) -> bool:
        """Whether any packet goes out (an empty answer still sends one empty LIF_BOXES_3D packet)."""
        return self.wire_bytes > 0


@functools.lru_cache(maxsize=4096)
def _wire_bytes(n_centres: int, n_boxes: int) -> int:
    return frame_wire_bytes(n_centres, n_boxes, signed=True)


def _own_certainty(xy_world: F64, scores: F64, own_u: NDArray[np.float32], grid: BevGrid, origin: F64,
                   phi: float) -> F64:
    """1 - U_j at each item's own BEV cell; outside the own grid, 1 - U of the item's own score (|s - φ|)."""
    rc, inside = grid.xy_to_cell(xy_world - origin)
    out = np.abs(scores - phi)
    out[inside] = 1.0 - own_u[rc[inside, 0], rc[inside, 1]].astype(np.float64)
    return np.clip(out, 0.0, 1.0)


def _asked(xy_world: F64, requests: Sequence[codec.UncertaintyRequest]) -> NDArray[np.bool_]:
    asked = np.zeros(len(xy_world), dtype=bool)
    for req in requests:
        asked |= codec.request_cells_at(req, xy_world)
    return asked


def _near_any(xy: F64, others_xy: F64, radius_m: float) -> NDArray[np.bool_]:
    """Whether each of ``xy`` (N, 2) lies within ``radius_m`` of any of ``others_xy`` (M, 2) (N, M <= 255 x 10)."""
    d2 = ((xy[:, None, :] - others_xy[None, :, :]) ** 2).sum(axis=-1)
    return np.any(d2 <= radius_m * radius_m, axis=1)


def _largest_prefix(is_box: NDArray[np.bool_], limit: int | None) -> tuple[int, int]:
    """(items k, wire bytes) of the longest ranked prefix whose frame fits ``limit``; (0, 0) if none does.

    Wire bytes grow strictly with the prefix length, so a binary search finds it.
    """
    nb = np.concatenate([[0], np.cumsum(is_box)])
    nc = np.arange(len(nb)) - nb

    def cost(k: int) -> int:
        return _wire_bytes(int(nc[k]), int(nb[k]))

    n = len(is_box)
    if limit is None:
        return n, cost(n)
    if cost(0) > limit:
        return 0, 0
    lo, hi = 0, n  # cost(lo) fits; find the largest such lo
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if cost(mid) <= limit:
            lo = mid
        else:
            hi = mid - 1
    return lo, cost(lo)


def select_answer(results: FrameResults, own_uncertainty: ArrayLike, grid: BevGrid, origin_xy_world_m: ArrayLike,
                  requests: Sequence[codec.UncertaintyRequest], cfg: ExchangeConfig,
                  budget_left_bytes: int | None) -> Selection:
    """Choose which of this node's boxes and projected 2D centres to send its peers this frame.

    ``results``: this node's detections (world frame); ``own_uncertainty``: its U (H, W) on ``grid``, whose
    BEV origin is ``origin_xy_world_m`` (world metres); ``requests``: the peers' requests heard for this
    frame (see :meth:`edge.inbox.PeerInbox.requests_for`); ``budget_left_bytes``: signed wire bytes the answer
    may take (None, or ``cfg.budget_bytes <= 0``: no limit).

    Candidates are boxes with score >= ``min_box_score`` and centres with confidence >= ``min_centre_score``
    that the codec can carry (others are skipped and counted); with ``centre_box_radius_m > 0``, a centre
    within that distance of a candidate box is dropped (it says nothing the box does not). Value per item:
    ``"uncertainty"`` -- whether any request marks its xy, times 1 - U at its own BEV cell (items of value 0
    are not sent; no request at all falls back to objectness); ``"objectness"`` -- its score. Items go in
    decreasing value (ties: boxes first, then index order) while the frame's wire bytes stay within the budget.
    Raises ValueError for an unknown ranking or an uncertainty map that does not match the grid.
    """
    if cfg.ranking not in RANKINGS:
        raise ValueError(f"ExchangeConfig.ranking must be one of {RANKINGS}, got {cfg.ranking!r}")
    own_u = np.asarray(own_uncertainty, dtype=np.float32)
    if own_u.shape != grid.shape:
        raise ValueError(f"own_uncertainty has shape {own_u.shape}, the BEV grid is {grid.shape}")
    origin = np.asarray(origin_xy_world_m, dtype=np.float64).reshape(-1)[:2]
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_xy_world_m must be a finite (x, y), got {origin_xy_world_m!r}")

    boxes = np.asarray(results.boxes_world, dtype=np.float64).reshape(-1, 7)
    b_scores = np.asarray(results.box_scores, dtype=np.float64).reshape(-1)
    centres = np.asarray(results.centres_xy_world_m, dtype=np.float64).reshape(-1, 2)
    c_scores = np.asarray(results.centre_scores, dtype=np.float64).reshape(-1)
    with np.errstate(invalid="ignore"):
        b_cand = b_scores >= cfg.min_box_score
        c_cand = c_scores >= cfg.min_centre_score
    b_ok = b_cand & codec.codable_boxes(boxes, b_scores, origin)
    c_ok = c_cand & codec.codable_centers(centres, c_scores, origin)
    skipped = int(b_cand.sum() - b_ok.sum() + c_cand.sum() - c_ok.sum())
    b_idx, c_idx = np.flatnonzero(b_ok), np.flatnonzero(c_ok)
    xy = np.concatenate([boxes[b_idx, :2], centres[c_idx]])
    scores = np.concatenate([b_scores[b_idx], c_scores[c_idx]])
    is_box = np.concatenate([np.ones(len(b_idx), bool), np.zeros(len(c_idx), bool)])
    index = np.concatenate([b_idx, c_idx])

    ranking = cfg.ranking
    requests_used = 0
    if ranking == RANKING_UNCERTAINTY and not requests:
        ranking = RANKING_FALLBACK
    if ranking == RANKING_UNCERTAINTY:
        requests_used = len(requests)
        value = _asked(xy, requests) * _own_certainty(xy, scores, own_u, grid, origin, cfg.phi)
        keep = value > 0
        value, is_box, index = value[keep], is_box[keep], index[keep]
    else:
        value = scores
    if cfg.centre_box_radius_m > 0 and is_box.any() and not is_box.all():
        # against every ranked box, before the budget cut, so that a larger budget still never sends fewer
        # items; a car's box and centre lie in the same or the next cell (about the same value), so a tight
        # budget rarely keeps a centre whose box it cut
        drop = np.zeros(len(index), dtype=bool)
        drop[~is_box] = _near_any(centres[index[~is_box]], boxes[index[is_box], :2], cfg.centre_box_radius_m)
        value, is_box, index = value[~drop], is_box[~drop], index[~drop]
    order = np.lexsort((index, ~is_box, -value))  # primary: value desc; then boxes first; then index
    is_box, index = is_box[order], index[order]
    # never more records than one frame's 255 parts carry (keeps the ranked prefix)
    over = (np.cumsum(is_box) > MAX_FRAME_BOXES) | (np.cumsum(~is_box) > MAX_FRAME_CENTRES)
    if over.any():
        cut = int(np.argmax(over))
        is_box, index = is_box[:cut], index[:cut]

    limit = None if (budget_left_bytes is None or cfg.budget_bytes <= 0) else int(budget_left_bytes)
    k, wire = _largest_prefix(is_box, limit)
    is_box, index = is_box[:k], index[:k]
    return Selection(box_indices=tuple(int(i) for i in index[is_box]),
                     centre_indices=tuple(int(i) for i in index[~is_box]),
                     wire_bytes=int(wire), ranking=ranking, requests_used=requests_used,
                     skipped_out_of_range=skipped)


def answer_messages(results: FrameResults, selection: Selection, origin_xy_world_m: ArrayLike, t_capture_us: int,
                    frame_seq: int) -> list[Any]:
    """The selection as MAVLink messages: LIF_BOXES_3D / LIF_CENTERS_2D of this frame, positions relative to the
    sender's BEV origin ``origin_xy_world_m`` on the wire (world metres; z stays world z).

    An empty selection that fits the budget gives one empty LIF_BOXES_3D packet (peers learn the frame ran);
    a selection with ``wire_bytes == 0`` gives ``[]`` (nothing is sent). ``t_capture_us``/``frame_seq`` are
    this node's frame's.
    """
    if not selection.sends:
        return []
    o = np.asarray(origin_xy_world_m, dtype=np.float64).reshape(-1)[:2]
    bi = np.asarray(selection.box_indices, dtype=np.int64)
    ci = np.asarray(selection.centre_indices, dtype=np.int64)
    return codec.encode_frame(np.asarray(results.boxes_world, dtype=np.float64).reshape(-1, 7)[bi],
                              np.asarray(results.box_scores, dtype=np.float64)[bi],
                              np.asarray(results.centres_xy_world_m, dtype=np.float64).reshape(-1, 2)[ci],
                              np.asarray(results.centre_scores, dtype=np.float64)[ci], o, int(t_capture_us),
                              int(frame_seq))
