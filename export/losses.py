"""CenterNet losses for the BEV head and the 2D head."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)

from lifcore.box_coding import DIR_CHANNEL


def focal_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-4,
               ignore: torch.Tensor | None = None) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), normalised by the peaks.

    ``pred`` after the sigmoid, ``target`` Gaussian heatmaps in [0, 1], same shape. ``ignore``
    (same shape, [0, 1]): Gaussians of objects that are neither positives nor background; the
    negative term is reduced by ``(1 − ignore)^4`` as it is around a positive.
    """
    p = pred.clamp(eps, 1.0 - eps)
    pos = target.eq(1.0).float()
    neg = 1.0 - pos
    if ignore is not None:
        neg = neg * (1 - ignore) ** 4
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p**2 * (1 - target) ** 4 * neg
    n_pos = pos.sum()
    return -(pos_loss.sum() + neg_loss.sum()) / n_pos.clamp(min=1.0)


def _flat_index(cells: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(..., 2) integer (row, col) cells -> their index in a row-major (H, W) map, clamped into it."""
    return (cells[..., 0].clamp(0, H - 1) * W + cells[..., 1].clamp(0, W - 1)).long()


def gather_cells(maps: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Values of (B, C, H, W) maps at (B, K, 2) integer (row, col) cells -> (B, K, C)."""
    B, C, H, W = maps.shape
    idx = _flat_index(cells, H, W)  # (B, K)
    flat = maps.reshape(B, C, H * W)
    return torch.gather(flat, 2, idx.unsqueeze(1).expand(B, C, idx.shape[1])).transpose(1, 2)


# CenterPoint's weighting: L1 summed over the regression channels, times 0.25, per object
REG_WEIGHT = 0.25


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L1 summed over channels, averaged over the valid rows: pred/target (B, K, C), mask (B, K)."""
    m = mask.unsqueeze(-1)
    return (torch.abs(pred - target) * m).sum() / m.sum().clamp(min=1.0)


# the direction bin's cross-entropy weight (SECOND uses 0.2 beside a 2.0 box loss; ours is ~1)
DIR_WEIGHT = 0.2


def masked_bce(logit: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of (B, K) logits against {0, 1} targets, averaged over the valid rows."""
    bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    return (bce * mask).sum() / mask.sum().clamp(min=1.0)


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))  # (d_row, d_col)


def neighbour_targets(cells: torch.Tensor, reg: torch.Tensor, mask: torch.Tensor, shape: tuple[int, int]
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The regression targets of the 8 cells around each box's centre cell: (B, 8K, 2) cells, (B, 8K, C) targets,
    (B, 8K) mask, from the centre rows (B, K, 2) / (B, K, C) / (B, K) of a grid of ``shape`` (H, W).

    A heatmap peak one cell off its car's centre decodes that cell's regression (``lifcore.box_coding.decode``:
    ``col + dx``); trained at the centre only, that cell's offset is whatever the head says there. Here a
    neighbour's offset is the centre's relative to itself (``dx - d_col``, ``dy - d_row``: in [-1, 2)), the other
    channels the box's own. Left out: cells outside the grid, cells that are some box's centre cell (theirs
    is the centre target) and cells around two boxes."""
    B, K, _ = cells.shape
    H, W = shape
    m = mask.float()
    offsets = torch.tensor(_NEIGHBOURS, device=cells.device, dtype=cells.dtype)  # (8, 2)
    n_cells = (cells[:, None] + offsets[None, :, None]).reshape(B, 8 * K, 2)  # offset after offset, K boxes each
    n_reg = reg[:, None].repeat(1, 8, 1, 1)
    n_reg[..., 0] -= offsets[:, 1, None].to(reg.dtype)
    n_reg[..., 1] -= offsets[:, 0, None].to(reg.dtype)
    inside = (n_cells[..., 0] >= 0) & (n_cells[..., 0] < H) & (n_cells[..., 1] >= 0) & (n_cells[..., 1] < W)
    n_idx = _flat_index(n_cells, H, W)
    n_m = m.repeat(1, 8)
    occupied = torch.zeros(B, H * W, device=cells.device).scatter_add_(1, _flat_index(cells, H, W), m)
    claimed = torch.zeros(B, H * W, device=cells.device).scatter_add_(1, n_idx, n_m * inside)
    # a cell around two cars has no one right offset: left out like a centre cell
    alone = (torch.gather(occupied, 1, n_idx) == 0) & (torch.gather(claimed, 1, n_idx) == 1)
    return n_cells, n_reg.reshape(B, 8 * K, -1), mask.repeat(1, 8) * (inside & alone).to(mask.dtype)


def gate_loss(parts: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The peer-box gate's supervision (:class:`export.models.PeerBoxPath`): at each car's centre cell where a
    peer's box is present, per regression channel, binary cross-entropy of the gate toward 1 where the peer's value
    is closer to the target than the head's own, else toward 0 (the direction bin compared as probabilities).

    Why: trained only through the fused regression, the gate stayed near its even start and LIF's box of a car
    only a peer sees lay farther from it than the peer's own box (issue 13's probe: 0.60 against 0.48 m median).
    The target compares values the head and the peer already have (detached): it moves the gate, not them.
    """
    cells, gt, mask = batch["bev_cells"], batch["bev_reg"], batch["bev_mask"]
    logit = gather_cells(parts["gate_logit"], cells)
    own, peer = gather_cells(parts["reg_own"], cells).detach(), gather_cells(parts["peer"], cells).detach()
    present = gather_cells(parts["present"].expand_as(parts["gate_logit"]), cells)
    own[..., DIR_CHANNEL] = torch.sigmoid(own[..., DIR_CHANNEL])
    peer[..., DIR_CHANNEL] = torch.sigmoid(peer[..., DIR_CHANNEL])
    target = (torch.abs(peer - gt) < torch.abs(own - gt)).float()
    m = mask.unsqueeze(-1) * present
    bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    return (bce * m).sum() / m.sum().clamp(min=1.0)


def detection_losses(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                     neighbour_weight: float = 0.0) -> dict[str, torch.Tensor]:
    """The terms of stage 1 (BEV heat, BEV reg, BEV direction bin, 2D heat, 2D reg) and their sum ``total``;
    with ``neighbour_weight`` > 0 also the BEV reg and direction terms at the 8 cells around each centre
    (:func:`neighbour_targets`), times that weight."""
    pred = gather_cells(out["reg"], batch["bev_cells"])
    box_ch = [c for c in range(pred.shape[-1]) if c != DIR_CHANNEL]
    losses = {
        "bev_heat": focal_loss(out["heatmap"], batch["heatmap"], ignore=batch.get("heat_ignore")),
        "bev_reg": REG_WEIGHT * masked_l1(pred[..., box_ch], batch["bev_reg"][..., box_ch], batch["bev_mask"]),
        "bev_dir": DIR_WEIGHT * masked_bce(pred[..., DIR_CHANNEL], batch["bev_reg"][..., DIR_CHANNEL],
                                           batch["bev_mask"]),
    }
    if neighbour_weight > 0:
        n_cells, n_reg, n_mask = neighbour_targets(batch["bev_cells"], batch["bev_reg"], batch["bev_mask"],
                                                   tuple(out["reg"].shape[-2:]))
        n_pred = gather_cells(out["reg"], n_cells)
        losses["bev_reg_nb"] = neighbour_weight * REG_WEIGHT * masked_l1(
            n_pred[..., box_ch], n_reg[..., box_ch], n_mask)
        losses["bev_dir_nb"] = neighbour_weight * DIR_WEIGHT * masked_bce(
            n_pred[..., DIR_CHANNEL], n_reg[..., DIR_CHANNEL], n_mask)
    if "det2d_heat" in out:
        h2, r2 = out["det2d_heat"].flatten(0, 1), out["det2d_reg"].flatten(0, 1)
        losses["det2d_heat"] = focal_loss(h2, batch["det2d_heat"].flatten(0, 1))
        losses["det2d_reg"] = REG_WEIGHT * masked_l1(
            gather_cells(r2, batch["det2d_cells"].flatten(0, 1)),
            batch["det2d_reg"].flatten(0, 1),
            batch["det2d_mask"].flatten(0, 1),
        )
    losses["total"] = sum(losses.values())
    return losses
