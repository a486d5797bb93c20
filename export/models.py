"""The LIF networks (PyTorch, ONNX-exportable standard ops only).

Two stages, split where the runtime acts between them (the edge exchanges
messages after stage 1):

``LifEncoder`` — one UAV's 5 images -> BEV features F, single-agent head, 2D head::

    images        (B, N, 3, Hi, Wi)  float, BGR scaled to [0, 1]
    sample_grid   (B, S*D*H, W, 2)   lifcore.bev_sampling.slot_sampling: S slots per (height, cell)
                                     into the camera atlas (S varies per batch: a dynamic ONNX axis)
    sample_count  (B, D, H, W)       cameras seeing each (height, cell)
    -> bev_feat   (B, C, H, W)       F
       heatmap    (B, 1, H, W)       single-agent S, after the sigmoid
       reg        (B, 9, H, W)       lifcore.box_coding.REG_CHANNELS
       det2d_heat (B, N, 1, Hi/8, Wi/8)  2D centre heatmap per camera, after the sigmoid
       det2d_reg  (B, N, 4, Hi/8, Wi/8)  dx, dy (stride-8 cells), log w, log h (pixels)

``LifFusion`` — F plus what peers sent -> fused head::

    bev_feat (B, C, H, W), vpe_map (B, 1, H, W) (lifcore.raster.rasterize_vpe),
    bobev (B, Cb, H, W) (lifcore.raster.rasterize_boxes; Cb = 10 for the "offset" layout, 5 for "paper")
    -> heatmap (B, 1, H, W), reg (B, 9, H, W)

F' = F + vpe_map ⊙ Q (Q ∈ R^C learned: VPE); H = concat(F', BoBEV) -> CenterHead.
With vpe_map = 0 and bobev = 0 the fusion network is the single-agent detector.

Why grid_sample for the view transform: the UAV looks down from ~65 m at an almost
flat town, so a BEV cell's content is well located by projecting the cell centre
at a few heights into each camera (no depth distribution to learn, unlike LSS);
the grid comes from calibration and pose in numpy, and GridSample is a standard
ONNX op (opset 16+), so the exported model has no custom op. The cameras' features
are sampled as one atlas image at S slots per point (lifcore.bev_sampling.slot_sampling):
a BEV point is seen by at most 3 of the 5 cameras, so this samples 3/5 of the points a
per-camera sampling would, and needs no validity multiply (unused slots fall outside).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from lifcore.box_coding import DIR_NORMAL_RAD, N_REG, REG_CHANNELS
from lifcore.raster import BOBEV_LAYOUTS, COUNT_SCALE, bobev_channels


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the networks; the defaults are the ~5 GFLOP preset (see README)."""

    image_width_px: int = 400
    image_height_px: int = 224
    n_cameras: int = 5
    n_heights: int = 2
    img_channels: int = 64
    bev_channels: int = 64
    bev_mid_channels: int = 96
    head_channels: int = 32


def conv_bn(c_in: int, c_out: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class ImageBackbone(nn.Module):
    """Image features at two strides: 8 for the 2D head, 4 for the view transform.

    Two overlapping 3x3 stride-2 convs (3 -> 24 -> C/2) and one more 3x3 layer at stride 4,
    wide 3x3 layers at stride 8 (thin layers at high resolution are memory-bound on CPUs:
    DESIGN §8), and a top-down merge back to stride 4 with a bilinear upsample. At 400 px a
    car is ~8 px long, so a stride-8 cell holds a whole car and its BEV position (1.6 m
    cells, ~2.3 m per stride-4 cell at 100 m) needs the finer map. Why not the earlier 4x4
    patchify stem and nearest upsamples: their projected 2D centres missed by ~2 px even
    near the UAV, and the view transform's bilinear taps read blocky maps (issue 13).
    """

    def __init__(self, c: int, stem_channels: int = 24) -> None:
        super().__init__()
        c4 = max(8, c // 2)
        self.stem = nn.Sequential(conv_bn(3, stem_channels, 3, 2), conv_bn(stem_channels, c4, 3, 2))
        self.s4 = conv_bn(c4, c4)
        self.down = conv_bn(c4, c, 3, 2)
        self.body = nn.Sequential(conv_bn(c, c), conv_bn(c, c))
        self.lat4 = nn.Sequential(nn.Conv2d(c4, c, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, Hi, Wi) -> stride-8 (B, C, Hi/8, Wi/8) and stride-4 (B, C, Hi/4, Wi/4) features."""
        x4 = self.s4(self.stem(x))
        x8 = self.down(x4)
        x8 = x8 + self.body(x8)
        # scale_factor, not size=x4.shape: the exported Resize keeps static shapes (the FLOP count and
        # onnxruntime's shape inference need them); the stride-2 maps are exactly half (even sizes)
        up = F.interpolate(x8, scale_factor=2.0, mode="bilinear", align_corners=False)
        f4 = torch.relu(self.lat4(x4) + up)
        return x8, f4


class Head2D(nn.Module):
    """CenterNet-style 2D head per camera: centre heatmap + (dx, dy, log w, log h)."""

    def __init__(self, c: int, mid: int) -> None:
        super().__init__()
        self.shared = conv_bn(c, mid)
        self.heat = nn.Conv2d(mid, 1, 1)
        self.reg = nn.Conv2d(mid, 4, 1)
        nn.init.constant_(self.heat.bias, -2.19)  # prior 0.1, as CenterNet

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.shared(x)
        return torch.sigmoid(self.heat(h)), self.reg(h)


class CenterHead(nn.Module):
    """BEV CenterHead: heatmap (sigmoid) and the 8 regression channels of lifcore.box_coding."""

    def __init__(self, c: int, mid: int) -> None:
        super().__init__()
        self.shared = conv_bn(c, mid)
        self.heat = nn.Conv2d(mid, 1, 1)
        self.reg = nn.Conv2d(mid, N_REG, 1)
        nn.init.constant_(self.heat.bias, -2.19)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.shared(x)
        return torch.sigmoid(self.heat(h)), self.reg(h)


class BevBlock(nn.Module):
    """One down-up stage at half resolution with a full-resolution skip."""

    def __init__(self, c_in: int, c_out: int, mid: int) -> None:
        super().__init__()
        self.down = nn.Sequential(conv_bn(c_in, mid, 3, 2), conv_bn(mid, mid))
        self.up = nn.Conv2d(mid, c_out, 1)
        self.skip = nn.Conv2d(c_in, c_out, 1)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.interpolate(self.up(self.down(x)), scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.act(self.skip(x) + y)


def camera_atlas(feat: torch.Tensor) -> torch.Tensor:
    """(B, N, C, h, w) camera features -> (B, C, N·(h+1), w): stacked rows, a zero row after each camera."""
    B, N, C, h, w = feat.shape
    padded = F.pad(feat, (0, 0, 0, 1))  # the zero row: taps past a camera's edge read 0, as zero padding does
    return padded.permute(0, 2, 1, 3, 4).reshape(B, C, N * (h + 1), w)


def view_transform(feat: torch.Tensor, sample_grid: torch.Tensor, sample_count: torch.Tensor) -> torch.Tensor:
    """Camera features -> BEV: the mean over the cameras seeing each (height, cell) of the bilinear samples.

    feat (B, N, C, h, w), sample_grid (B, S·D·H, W, 2), sample_count (B, D, H, W) -> (B, C·D, H, W),
    channel c·D + d for feature c at height d.
    """
    B, C = feat.shape[0], feat.shape[2]
    D, H, W = sample_count.shape[1], sample_count.shape[2], sample_count.shape[3]
    s = F.grid_sample(camera_atlas(feat), sample_grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    s = s.reshape(B, C, -1, D, H, W).sum(dim=2)  # over the S slots
    return (s / sample_count.clamp(min=1.0).unsqueeze(1)).reshape(B, C * D, H, W)


class LifEncoder(nn.Module):
    """Stage 1: images + sampling geometry -> F, single-agent head, 2D head (shapes above).

    Split in two so Early fusion can put any number of cameras into one BEV:
    :meth:`image_features` per image, :meth:`bev_from_features` per BEV grid.
    """

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.backbone = ImageBackbone(cfg.img_channels)
        self.head2d = Head2D(cfg.img_channels, cfg.head_channels)
        self.lift = conv_bn(cfg.n_heights * cfg.img_channels, cfg.bev_channels, 1)
        self.bev = BevBlock(cfg.bev_channels, cfg.bev_channels, cfg.bev_mid_channels)
        self.head = CenterHead(cfg.bev_channels, cfg.head_channels)

    def image_features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(M, 3, Hi, Wi) -> stride-4 features for the BEV, 2D heatmap and 2D reg (stride 8)."""
        f8, f4 = self.backbone(images)
        h2d, r2d = self.head2d(f8)
        return f4, h2d, r2d

    def bev_from_features(self, feat: torch.Tensor, sample_grid: torch.Tensor,
                          sample_count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """feat (B, N, C, h, w) of N cameras -> F, heatmap, reg (the mean over the cameras seeing a cell)."""
        bev_feat = self.bev(self.lift(view_transform(feat, sample_grid, sample_count)))
        heat, reg = self.head(bev_feat)
        return bev_feat, heat, reg

    def forward(
        self, images: torch.Tensor, sample_grid: torch.Tensor, sample_count: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        B, N = images.shape[0], images.shape[1]
        f4, h2d, r2d = self.image_features(images.reshape(B * N, 3, images.shape[3], images.shape[4]))
        bev_feat, heat, reg = self.bev_from_features(f4.reshape(B, N, *f4.shape[1:]), sample_grid, sample_count)
        fh, fw = h2d.shape[-2], h2d.shape[-1]
        return bev_feat, heat, reg, h2d.reshape(B, N, 1, fh, fw), r2d.reshape(B, N, 4, fh, fw)


class FusionBlock(nn.Module):
    """Residual update of F from concat(F', BoBEV): a down-up stage plus a full-resolution 3x3 path
    (depthwise 3x3, then a 1x1 over it and the input), whose output layers start at zero, so an
    untrained fusion network is exactly the single-agent head it starts from.

    Why the full-resolution path: a peer's box is pinned by sub-cell values (its centre offset,
    its anti-aliased footprint) that a stride-2 stage blurs; the 3x3 path lets the head read a
    cell's neighbours at full resolution for ~0.3 GFLOP (a dense 3x3 would cost ~1.4 GFLOP).
    """

    def __init__(self, c_in: int, c_out: int, mid: int) -> None:
        super().__init__()
        self.down = nn.Sequential(conv_bn(c_in, mid, 3, 2), conv_bn(mid, mid))
        self.up = nn.Conv2d(mid, c_out, 1)
        self.local = nn.Sequential(nn.Conv2d(c_in, c_in, 3, 1, 1, groups=c_in, bias=False), nn.BatchNorm2d(c_in),
                                   nn.ReLU(inplace=True))
        self.skip = nn.Conv2d(2 * c_in, c_out, 1)  # over concat(x, local(x)): a linear and a 3x3 path
        for m in (self.up, self.skip):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.interpolate(self.up(self.down(x)), scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.skip(torch.cat([x, self.local(x)], dim=1)) + y


def peer_box_code(bobev: torch.Tensor) -> torch.Tensor:
    """The "offset" BoBEV (B, 10, H, W) -> the owner box's parameters in the head's coding (B, 9, H, W).

    Inverts lifcore.raster's channels into lifcore.box_coding's REG_CHANNELS at every cell: the
    sub-cell centre (BoBEV dx = (centre − cell centre) / 2 cells, the head's dx in cells from the
    cell's corner), log sizes, the yaw's axis (sin 2θ = 2 sin θ cos θ, cos 2θ = cos² θ − sin² θ) and the
    direction bin as a logit (the heading's component along DIR_NORMAL_RAD, times 8: ±1 -> ±8, sure).
    z is not sent (0 here; :class:`PeerBoxPath` never takes it). Cells without a box give finite junk
    that the path's presence mask removes.
    """
    ch = {n: bobev[:, i : i + 1] for i, n in enumerate(BOBEV_LAYOUTS["offset"])}
    s, c = ch["sin"], ch["cos"]
    code = {
        "dx": 2.0 * ch["dx"] + 0.5, "dy": 2.0 * ch["dy"] + 0.5, "z": torch.zeros_like(s),
        "log_l": torch.log((10.0 * ch["l"]).clamp(min=0.1)), "log_w": torch.log((5.0 * ch["w"]).clamp(min=0.1)),
        "log_h": torch.log((5.0 * ch["h"]).clamp(min=0.1)),
        "sin_2yaw": 2.0 * s * c, "cos_2yaw": c * c - s * s,
        "dir": 8.0 * (c * float(np.cos(DIR_NORMAL_RAD)) + s * float(np.sin(DIR_NORMAL_RAD))),
    }
    return torch.cat([code[n] for n in REG_CHANNELS], dim=1)


def box_present(bobev: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W): 1 where a received box covers the cell ("offset" BoBEV's count > 0), else 0."""
    return (bobev[:, BOBEV_LAYOUTS["offset"].index("count")][:, None] * COUNT_SCALE).clamp(max=1.0)


class PeerBoxPath(nn.Module):
    """A gated shortcut from a received box's own parameters to the fused regression ("offset" layout).

    reg' = reg + g ⊙ present ⊙ (peer − reg), with g = sigmoid(1x1 conv of (H, BoBEV)) per regression
    channel, present = 1 where a box covers the cell (count > 0), peer = :func:`peer_box_code`. Why:
    the fused head otherwise re-detects a peer's car from convolved features, and its box lies ~0.5 m
    from the one the peer sent to the codec's 2 cm (issue 13: LIF's AP@0.5 trailed Late fusion's while
    its AP@4 led); the gate learns where to keep the peer's box and where the ego's own view is better.
    It starts at g = 0.5 (an even blend); z is never taken (the message does not carry it).
    """

    def __init__(self, c_feat: int, n_bobev: int) -> None:
        super().__init__()
        self.gate = nn.Conv2d(c_feat + n_bobev, N_REG, 1)
        nn.init.zeros_(self.gate.weight)
        nn.init.zeros_(self.gate.bias)
        takes = torch.ones(1, N_REG, 1, 1)
        takes[:, REG_CHANNELS.index("z")] = 0.0
        self.register_buffer("takes", takes)

    def forward(self, h: torch.Tensor, bobev: torch.Tensor, reg: torch.Tensor) -> torch.Tensor:
        present = box_present(bobev)
        g = torch.sigmoid(self.gate(torch.cat([h, bobev], dim=1))) * present * self.takes
        return reg + g * (peer_box_code(bobev) - reg)

    def parts(self, h: torch.Tensor, bobev: torch.Tensor) -> dict[str, torch.Tensor]:
        """What the gate decides between, for its supervision in training (:func:`export.losses.gate_loss`):
        the gate's logits (B, 9, H, W), the peer's box code, and where a box is present (B, 1, H, W)."""
        return {"gate_logit": self.gate(torch.cat([h, bobev], dim=1)), "peer": peer_box_code(bobev),
                "present": box_present(bobev) * self.takes}


PEER_HEAT_SIGMA_CELLS = 5.0 / 6.0  # the targets' Gaussian at the smallest radius (2 cells: lifcore.box_coding)


class PeerHeatPath(nn.Module):
    """A gated shortcut from a received box's score to the fused heat, in logit space ("offset" layout).

    logit' = logit + g ⊙ present ⊙ (peer − logit), peer = logit of the owner's value times a Gaussian of the
    cell's distance to the owner's centre (the targets' shape), g = sigmoid(1x1 conv of (H, BoBEV, peer heat)).
    Why: the fused heat otherwise re-scores a peer's car from convolved features; a peer's own confidence
    ranks its boxes by how well it saw them, which the AP at 0.5 m rewards. Starts at g = sigmoid(-2).
    """

    def __init__(self, c_feat: int, n_bobev: int) -> None:
        super().__init__()
        self.gate = nn.Conv2d(c_feat + n_bobev + 1, 1, 1)
        nn.init.zeros_(self.gate.weight)
        nn.init.constant_(self.gate.bias, -2.0)

    def forward(self, h: torch.Tensor, bobev: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
        lay = BOBEV_LAYOUTS["offset"]
        present = box_present(bobev)
        d2 = 4.0 * (bobev[:, lay.index("dx")][:, None] ** 2 + bobev[:, lay.index("dy")][:, None] ** 2)
        p = (bobev[:, lay.index("score")][:, None] * torch.exp(-d2 / (2.0 * PEER_HEAT_SIGMA_CELLS**2)))
        p = p.clamp(1e-3, 1.0 - 1e-3)
        peer = torch.log(p) - torch.log1p(-p)
        g = torch.sigmoid(self.gate(torch.cat([h, bobev, p], dim=1))) * present
        return logit + g * (peer - logit)


class LifFusion(nn.Module):
    """Stage 2: F + VPE map + BoBEV -> fused CenterHead (shapes above).

    F' = F + vpe_map ⊙ Q; H = F' + block(concat(F', BoBEV)); heads on H, and with the "offset"
    layout the regression passes :class:`PeerBoxPath` and the heat's logit :class:`PeerHeatPath`
    (the paper's 5-channel layout has no centre offset to keep, and stays the paper's method).
    The head starts as a copy of stage 1's (:meth:`init_from_encoder`), and the block at zero, so
    training only has to learn what the peers add. ``use_vpe`` / ``use_bobev`` give the ablation rows
    (VPE only, LIF base = BoBEV only, LIF full = both); a disabled input is ignored so one export
    serves every variant.
    """

    def __init__(self, cfg: ModelConfig | None = None, use_vpe: bool = True, use_bobev: bool = True,
                 bobev_layout: str = "offset") -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.use_vpe, self.use_bobev, self.bobev_layout = use_vpe, use_bobev, bobev_layout
        self.bobev_channels = bobev_channels(bobev_layout)
        self.q = nn.Parameter(torch.zeros(1, cfg.bev_channels, 1, 1))  # VPE's learned vector Q
        nn.init.normal_(self.q, std=0.1)
        self.block = FusionBlock(cfg.bev_channels + self.bobev_channels, cfg.bev_channels, cfg.bev_mid_channels)
        self.head = CenterHead(cfg.bev_channels, cfg.head_channels)
        self.peer_path = PeerBoxPath(cfg.bev_channels, self.bobev_channels) \
            if use_bobev and bobev_layout == "offset" else None
        self.heat_path = PeerHeatPath(cfg.bev_channels, self.bobev_channels) \
            if use_bobev and bobev_layout == "offset" else None
        self.block_input_pad = 0  # zero channels after concat(F', BoBEV): 0 in training (see padded_for_export)

    def init_from_encoder(self, encoder: LifEncoder) -> None:
        """Start the fused head from the single-agent head of a trained encoder."""
        self.head.load_state_dict(encoder.head.state_dict())

    def forward(
        self, bev_feat: torch.Tensor, vpe_map: torch.Tensor, bobev: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        heat, reg, _ = self._run(bev_feat, vpe_map, bobev, with_parts=False)
        return heat, reg

    def forward_parts(
        self, bev_feat: torch.Tensor, vpe_map: torch.Tensor, bobev: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """:meth:`forward` and, with the peer-box path, its gate's parts (:meth:`PeerBoxPath.parts`) with the
        head's own regression before the path (``reg_own``); empty without the path."""
        return self._run(bev_feat, vpe_map, bobev, with_parts=True)

    def _run(self, bev_feat: torch.Tensor, vpe_map: torch.Tensor, bobev: torch.Tensor, with_parts: bool
             ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        f = bev_feat + vpe_map * self.q if self.use_vpe else bev_feat
        b = bobev if self.use_bobev else torch.zeros_like(bobev)
        x = [f, b]
        if self.block_input_pad:
            x.append(torch.zeros_like(b[:, :1]).expand(-1, self.block_input_pad, -1, -1))
        h = f + self.block(torch.cat(x, dim=1))
        hs = self.head.shared(h)
        logit, reg = self.head.heat(hs), self.head.reg(hs)
        if self.heat_path is not None:
            logit = self.heat_path(h, b, logit)
        heat = torch.sigmoid(logit)
        parts: dict[str, torch.Tensor] = {}
        if self.peer_path is not None:
            if with_parts:  # the gate's conv again: only the supervised runs pay for it
                parts = {"reg_own": reg, **self.peer_path.parts(h, b)}
            reg = self.peer_path(h, b, reg)
        return heat, reg, parts


def padded_for_export(fusion: LifFusion, multiple: int = 16) -> LifFusion:
    """The same function as ``fusion`` (a copy, eval mode) with its block's input concat(F', BoBEV) widened by
    zero channels to a multiple of ``multiple``.

    Why: onnxruntime runs a convolution in its blocked NCHWc layout only when its input channels are a
    multiple of the block (8 with AVX2, 16 with AVX-512); at 64 + 10 BoBEV channels the block's stride-2
    3x3 and its depthwise 3x3 ran in the plain layout. The extra input channels are zeros and every weight
    that reads them is zero (their depthwise BatchNorm maps 0 to 0), so each output is the same sum plus
    zero terms; only the order of the float additions may change (the export's parity check compares the
    result with ``fusion`` itself).
    """
    import copy

    out = copy.deepcopy(fusion).eval()
    blk = out.block
    c_in = blk.local[0].in_channels
    pad = -c_in % multiple
    if pad == 0 or out.block_input_pad:
        return out
    wide = c_in + pad
    with torch.no_grad():
        down0 = blk.down[0][0]
        conv = nn.Conv2d(wide, down0.out_channels, 3, down0.stride, 1, bias=False)
        conv.weight.zero_()
        conv.weight[:, :c_in] = down0.weight
        blk.down[0][0] = conv
        dw = nn.Conv2d(wide, wide, 3, 1, 1, groups=wide, bias=False)
        dw.weight.zero_()
        dw.weight[:c_in] = blk.local[0].weight
        bn_old = blk.local[1]
        bn = nn.BatchNorm2d(wide, eps=bn_old.eps).eval()
        bn.weight.zero_()  # the zero channels: gamma = beta = 0 and mean 0, var 1, so BN(0) = 0
        bn.bias.zero_()
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0)
        for name in ("weight", "bias", "running_mean", "running_var"):
            getattr(bn, name)[:c_in] = getattr(bn_old, name)
        blk.local[0], blk.local[1] = dw, bn
        skip = nn.Conv2d(2 * wide, blk.skip.out_channels, 1)
        skip.weight.zero_()
        skip.weight[:, :c_in] = blk.skip.weight[:, :c_in]  # over x, then local(x), each now ``wide`` channels
        skip.weight[:, wide:wide + c_in] = blk.skip.weight[:, c_in:]
        skip.bias.copy_(blk.skip.bias)
        blk.skip = skip
    out.block_input_pad = pad
    return out


@dataclass(frozen=True)
class FusionVariant:
    """One fusion network ``lif train`` trains: its checkpoint, inputs, BoBEV layout and table row."""

    checkpoint: str
    use_vpe: bool
    use_bobev: bool
    bobev_layout: str
    row: str


FUSION_VARIANTS: dict[str, FusionVariant] = {
    "full": FusionVariant("stage2", True, True, "offset", "LIF full (ours, 10-ch BoBEV)"),
    "vpe": FusionVariant("stage2_vpe", True, False, "offset", "VPE only"),
    "bobev": FusionVariant("stage2_bobev", False, True, "offset", "LIF base (ours, 10-ch BoBEV)"),
    "paper": FusionVariant("stage2_paper", True, True, "paper", "LIF full (paper's 5-ch BoBEV)"),
}
