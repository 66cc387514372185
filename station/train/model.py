"""The segmentation networks in torch: PointNet++ (SSG) and the station's CDC variant.

The sampling and grouping indices come from station.segment.prep (numpy), so the graph
is gathers, 1x1 convolutions, max pooling and weighted sums: standard ONNX operators.
The station's model adds the seed's two modules (shared/design/science.md):
- the feature point adaptive weighting (FPAW) after every feature-propagation layer:
  F * sigmoid(W1(LReLU(W0(avgpool F))) + W1(LReLU(W0(maxpool F)))), pooled over points;
- a dense mapping head: 1x1 conv (a Linear on the channel axis), BatchNorm, ReLU, FPAW,
  dropout 0.1, widths decreasing.
The plain PointNet++ has the usual head (conv, BN, ReLU, dropout 0.5, conv).
"""

from __future__ import annotations

import torch
from torch import nn

from station.segment.prep import FEATURES, NetConfig

N_CLASSES = 3


def gather(feat: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """feat (B, N, C) channels last, idx (B, ...) int64 -> (B, ..., C)."""
    B, C = feat.shape[0], feat.shape[-1]
    flat = idx.reshape(B, -1, 1).expand(B, idx[0].numel(), C)
    return torch.gather(feat, 1, flat).reshape(tuple(idx.shape) + (C,))


class Norm(nn.Module):
    """BatchNorm over every leading position of a channels-last tensor (a 2D batch norm
    is the fast path on CPU, several times faster than BatchNorm2d here)."""

    def __init__(self, c: int):
        super().__init__()
        self.bn = nn.BatchNorm1d(c)

    def forward(self, x):
        return self.bn(x.reshape(-1, x.shape[-1])).reshape(x.shape)


def mlp(widths: list[int]) -> nn.Sequential:
    """Shared point-wise MLP on the last axis: Linear, BatchNorm, ReLU per layer."""
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b, bias=False), Norm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class FPAW(nn.Module):
    """Feature point adaptive weighting (the seed's Eq. 6): channel weights from the
    average and the maximum of each channel over the points, through shared W0, W1."""

    def __init__(self, channels: int, reduction: int = 4):
        super().__init__()
        hidden = max(channels // reduction, 4)
        self.w0 = nn.Linear(channels, hidden)  # a 1x1 Conv1d on the pooled vector
        self.act = nn.LeakyReLU(0.1)
        self.w1 = nn.Linear(hidden, channels)

    def forward(self, f: torch.Tensor) -> torch.Tensor:  # f (B, N, C)
        avg = f.mean(dim=1, keepdim=True)
        mx = f.amax(dim=1, keepdim=True)
        w = torch.sigmoid(self.w1(self.act(self.w0(avg))) + self.w1(self.act(self.w0(mx))))
        return f * w


class SetAbstraction(nn.Module):
    def __init__(self, c_in: int, widths: list[int], radius: float):
        super().__init__()
        self.radius = radius
        self.mlp = mlp([c_in + 3] + widths)

    def forward(self, xyz, feat, idx, grp):
        cen = gather(xyz, idx)  # (B, M, 3)
        rel = (gather(xyz, grp) - cen.unsqueeze(2)) / self.radius  # (B, M, K, 3)
        g = torch.cat([rel, gather(feat, grp)], dim=-1)
        return cen, self.mlp(g).amax(dim=2)


class FeaturePropagation(nn.Module):
    def __init__(self, c_in: int, widths: list[int], weighting: bool):
        super().__init__()
        self.mlp = mlp([c_in] + widths)
        self.fpaw = FPAW(widths[-1]) if weighting else None

    def forward(self, coarse_feat, fine_feat, nn_idx, w):
        up = (gather(coarse_feat, nn_idx) * w.unsqueeze(-1)).sum(dim=2)  # (B, M_fine, C)
        f = self.mlp(torch.cat([up, fine_feat], dim=-1))
        return self.fpaw(f) if self.fpaw is not None else f


class SegNet(nn.Module):
    """kind 'station' (CDC-PointNet++ plus the radius feature) or 'pointnet2' (plain)."""

    SA_WIDTHS = ([32, 32, 64], [64, 64, 128], [128, 128, 256], [256, 256, 256])
    FP_WIDTHS = ([256, 256], [256, 128], [128, 128], [128, 64])  # deepest first

    def __init__(self, kind: str = "station", cfg: NetConfig = NetConfig(), width: float = 1.0):
        super().__init__()
        if kind not in ("station", "pointnet2"):
            raise ValueError(f"kind: expected 'station' or 'pointnet2', got {kind!r}")
        self.kind, self.cfg = kind, cfg
        L = len(cfg.levels)
        s = lambda ws: [max(4, int(round(w * width))) for w in ws]  # noqa: E731
        sa_w = [s(w) for w in self.SA_WIDTHS[:L]]
        fp_w = [s(w) for w in self.FP_WIDTHS[-L:]]
        c0 = len(FEATURES)
        self.sa = nn.ModuleList()
        c = c0
        for li in range(L):
            self.sa.append(SetAbstraction(c, sa_w[li], cfg.levels[li].radius))
            c = sa_w[li][-1]
        skip = [c0] + [w[-1] for w in sa_w[:-1]]  # channels of level l-1, l = 1..L
        self.fp = nn.ModuleList()
        c_coarse = sa_w[-1][-1]
        for j, li in enumerate(range(L, 0, -1)):  # deepest first
            self.fp.append(FeaturePropagation(c_coarse + skip[li - 1], fp_w[j], kind == "station"))
            c_coarse = fp_w[j][-1]
        if kind == "station":
            head: list[nn.Module] = []
            widths = [c_coarse, s([64])[0], s([32])[0]]
            for a, b in zip(widths[:-1], widths[1:]):
                head += [nn.Linear(a, b, bias=False), Norm(b), nn.ReLU(inplace=True), FPAW(b), nn.Dropout(0.1)]
            head.append(nn.Linear(widths[-1], N_CLASSES))
        else:
            head = [nn.Linear(c_coarse, c_coarse, bias=False), Norm(c_coarse), nn.ReLU(inplace=True),
                    nn.Dropout(0.5), nn.Linear(c_coarse, N_CLASSES)]
        self.head = nn.Sequential(*head)

    def forward(self, feat, xyz, *level_inputs):
        """feat (B, N, C), xyz (B, N, 3), level_inputs: idx1, grp1, nn1, w1, idx2, ... (prep.input_names
        order). -> (B, N, 3) logits."""
        L = len(self.sa)
        xyzs, feats = [xyz], [feat]
        for li in range(L):
            idx, grp = level_inputs[4 * li], level_inputs[4 * li + 1]
            c, f = self.sa[li](xyzs[-1], feats[-1], idx, grp)
            xyzs.append(c)
            feats.append(f)
        f = feats[-1]
        for j, li in enumerate(range(L, 0, -1)):
            nn_idx, w = level_inputs[4 * (li - 1) + 2], level_inputs[4 * (li - 1) + 3]
            f = self.fp[j](f, feats[li - 1], nn_idx, w)
        return self.head(f)
