"""The MoSSNet-style network (after Shentu et al., RA-L 2024), written from its published description.

A residual U-Net over a 5-channel input [u, -v, R, G, B] predicts, per pixel, a 3D point, an
arc-length parameter s in (0, 1) and a weight w in (0, 1) (three separate decoders); a weighted
least-squares fit of a 4th-order polynomial in s to all pixels' points gives the backbone curve,
read at the markers' normalised arc lengths and at the tip. No map is supervised directly: the
loss is on the fitted curve only.
"""

from __future__ import annotations

import torch
from torch import nn

PROFILES: dict[str, tuple[int, ...]] = {
    "paper": (64, 128, 256, 256, 256),
    "cpu": (16, 32, 64, 64, 64),
}
DEGREE = 4


def _act() -> nn.Module:
    return nn.LeakyReLU(0.1, inplace=True)


def _conv(cin: int, cout: int, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=dilation, dilation=dilation), _act(), nn.BatchNorm2d(cout))


class ResContextBlock(nn.Module):
    """Stem: 1x1 shortcut + (3x3 conv, 3x3 dilated conv), each followed by LeakyReLU and BatchNorm."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.short = nn.Sequential(nn.Conv2d(cin, cout, 1), _act())
        self.body = nn.Sequential(_conv(cout, cout), _conv(cout, cout, dilation=2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.short(x)
        return s + self.body(s)


class ResBlock(nn.Module):
    """An encoder level: 2x2 max-pool, then 1x1 shortcut + two 3x3 convs."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.pool = nn.MaxPool2d(2)
        self.short = nn.Conv2d(cin, cout, 1)
        self.body = nn.Sequential(_conv(cin, cout), _conv(cout, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool(x)
        return self.short(x) + self.body(x)


class Up(nn.Module):
    """PixelShuffle x2 upsampling, concatenation with the skip, a 3x3 conv."""

    def __init__(self, cin: int, cskip: int, cout: int) -> None:
        super().__init__()
        self.up = nn.Sequential(nn.Conv2d(cin, 4 * cout, 3, padding=1), nn.PixelShuffle(2), _act())
        self.fuse = _conv(cout + cskip, cout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.fuse(torch.cat([self.up(x), skip], dim=1))


class Decoder(nn.Module):
    def __init__(self, widths: tuple[int, ...], out_ch: int) -> None:
        super().__init__()
        ups = []
        c = widths[-1]
        for skip in reversed(widths[:-1]):
            ups.append(Up(c, skip, skip))
            c = skip
        self.ups = nn.ModuleList(ups)
        self.head = nn.Conv2d(c, out_ch, 1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = feats[-1]
        for up, skip in zip(self.ups, reversed(feats[:-1])):
            x = up(x, skip)
        return self.head(x)


class MoSSNet(nn.Module):
    """x [B, 5, H, W] -> points [B, 3, H, W] (robot lengths), s [B, 1, H, W], w [B, 1, H, W].

    H and W must be multiples of 2^(len(widths) - 1).
    """

    def __init__(self, widths: tuple[int, ...] = PROFILES["paper"], in_ch: int = 5) -> None:
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        self.stem = ResContextBlock(in_ch, self.widths[0])
        self.levels = nn.ModuleList(ResBlock(a, b) for a, b in zip(self.widths[:-1], self.widths[1:]))
        self.dec_point = Decoder(self.widths, 3)
        self.dec_s = Decoder(self.widths, 1)
        self.dec_w = Decoder(self.widths, 1)

    @property
    def multiple(self) -> int:
        return 2 ** (len(self.widths) - 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        feats = [self.stem(x)]
        for level in self.levels:
            feats.append(level(feats[-1]))
        return (self.dec_point(feats), torch.sigmoid(self.dec_s(feats)), torch.sigmoid(self.dec_w(feats)))


def vandermonde(s: torch.Tensor, degree: int = DEGREE) -> torch.Tensor:
    """[..., N] -> [..., N, degree + 1]: 1, s, s^2, ..."""
    return torch.stack([s ** k for k in range(degree + 1)], dim=-1)


def fit_polynomial(points: torch.Tensor, s: torch.Tensor, w: torch.Tensor, reg: float = 1e-8,
                   degree: int = DEGREE) -> torch.Tensor:
    """Weighted least squares: coefficients [B, degree + 1, 3] of x(s) fitted to points [B, N, 3].

    solve(A^T W A / sum w + reg I, A^T W X / sum w): normalised by the total weight so `reg` means
    the same for any image size; differentiable in points, s and w. Solved in float64 (a quartic's
    normal matrix over s in [0, 1] is ill-conditioned for float32).
    """
    dtype = points.dtype
    A = vandermonde(s.to(torch.float64), degree)                    # B, N, D
    wd = w.to(torch.float64)
    total = wd.sum(dim=1).clamp_min(1e-12)[:, None, None]
    Aw = A * wd[..., None]
    ata = Aw.transpose(1, 2) @ A / total
    atx = Aw.transpose(1, 2) @ points.to(torch.float64) / total
    eye = torch.eye(degree + 1, dtype=torch.float64, device=points.device)
    return torch.linalg.solve(ata + reg * eye, atx).to(dtype)


def eval_polynomial(coeffs: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """coeffs [B, D, 3], s [M] (or [B, M]) -> points [B, M, 3]."""
    A = vandermonde(s.to(coeffs.dtype), coeffs.shape[1] - 1)
    if A.dim() == 2:
        A = A.expand(coeffs.shape[0], -1, -1)
    return A @ coeffs


def curve_points(model_out: tuple[torch.Tensor, torch.Tensor, torch.Tensor], s_eval: torch.Tensor,
                 reg: float = 1e-8) -> torch.Tensor:
    """The network's maps -> fitted curve points [B, M, 3] at arc lengths s_eval [M] (robot lengths)."""
    p, s, w = model_out
    B = p.shape[0]
    coeffs = fit_polynomial(p.flatten(2).transpose(1, 2), s.reshape(B, -1), w.reshape(B, -1), reg)
    return eval_polynomial(coeffs, s_eval)


def coordinate_channels(box: tuple[float, float, float, float], frame_wh: tuple[int, int],
                        out_hw: tuple[int, int]) -> torch.Tensor:
    """[2, H, W]: u and -v of each output pixel's centre, normalised to [-1, 1] over the full frame.

    The crop box (x0, y0, w, h) in source pixels is resized to out_hw, so output pixel (i, j) has
    its centre at source x = x0 + (j + 0.5) w / W, y = y0 + (i + 0.5) h / H (pixel edges at
    integers); u = 2 x / frame_w - 1, v = 2 y / frame_h - 1, and -v points up.
    """
    x0, y0, bw, bh = (float(v) for v in box)
    fw, fh = (float(v) for v in frame_wh)
    H, W = out_hw
    x = x0 + (torch.arange(W, dtype=torch.float64) + 0.5) * bw / W
    y = y0 + (torch.arange(H, dtype=torch.float64) + 0.5) * bh / H
    u = (2 * x / fw - 1)[None, :].expand(H, W)
    v = (2 * y / fh - 1)[:, None].expand(H, W)
    return torch.stack([u, -v]).to(torch.float32)
