"""MAIN's data association restricted to a window around the pose warp's prediction
(``"pose+learned"``'s learned correction; RAFT's local correlation, MAIN's volume).

For each receiver cell the raw volume holds the L2 distances from its feature to the
(2r+1)^2 sender cells around the cell the warp predicts (``window_volume``), and MAIN's
no-match distance |f_A|, with MAIN's own temperature: 290 channels at r = 8 against the
dense volume's 1,025. ``WindowSmoother`` is the paper's context- and uncertainty-aware
smoothing network over that volume: a three-level U-Net over the receiver's grid reads a
reduction of each cell's window distribution, its summaries (expected offset, no-match
probability, entropy), what the warp said there (its match score and no-match share),
whether the window's centre was the warp's own or extrapolated from a neighbour's, and
the receiver's own dirt estimate. It outputs per cell

    z_j = beta * log p_j + e_j - kappa * |o_j - mu|^2      (window offsets o_j)
    z_nm = beta * log p_nm + e_nm + delta                  (no match)

with ``beta`` the weight of the cell's own appearance evidence (a cell whose feature is
noise can drop it), ``mu`` a predicted offset and ``kappa`` its sharpness (the offsets of
a pose error vary smoothly over the grid, so a dirty cell can take them from its clean
neighbours), ``e`` a learned per-channel correction and ``delta`` a no-match offset. At
initialisation it is the raw volume. Trained with cross-entropy on the ground-truth cell
correspondences under pose noise drawn per sample over 0-5 m/deg (``learn/window.py``);
``window_alignment`` turns its argmax into the ``Alignment`` record ``MAIN.fuse`` reads.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from main_env.errors import ConfigError
from main_env.files import (
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)
from main_env.models.main import _add_unet, _unet

#: Channels of the per-cell context the smoother reads beside the window distribution:
#: the warp's match score and no-match share, whether the centre is the warp's own, the
#: receiver's dirt estimate.
CONTEXT = 4
#: Logit of a window cell outside the sender's grid (never chosen).
OUTSIDE = -1e4


def offsets(radius: int) -> np.ndarray:
    """int64 (W, 2) (dy, dx) of a (2 radius + 1)^2 window, row-major."""
    d = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    return np.stack([dy.ravel(), dx.ravel()], 1)


def window_centres(index: np.ndarray, matched: np.ndarray, grid_b: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per receiver cell the sender cell its window is centred on: the warp's ``index``
    where it ``matched`` (bool (Hs, Ws)), else the nearest matched cell's, moved by the
    receiver-grid step between the two (a first-order extrapolation of the warp). Returns
    (centres int64 (Hs, Ws) into the sender's flat cells, own bool (Hs, Ws)); with no
    matched cell at all every centre is the cell's own position clipped to the grid."""
    import cv2

    hs, ws = index.shape
    hb, wb = grid_b
    yy, xx = np.mgrid[0:hs, 0:ws]
    if not matched.any():
        return (np.clip(yy, 0, hb - 1) * wb + np.clip(xx, 0, wb - 1)), matched.copy()
    # labels of the nearest matched cell (distance transform of the unmatched ones)
    _, label = cv2.distanceTransformWithLabels((~matched).astype(np.uint8), cv2.DIST_L2, 5,
                                               labelType=cv2.DIST_LABEL_PIXEL)
    src = np.flatnonzero(matched.ravel())
    # label k (1-based) is the k-th zero pixel of the input in row-major order
    near = src[label.ravel() - 1]
    ny, nx = np.divmod(near, ws)
    cy, cx = np.divmod(index.ravel()[near], wb)
    ty = np.clip(cy + (yy.ravel() - ny), 0, hb - 1)
    tx = np.clip(cx + (xx.ravel() - nx), 0, wb - 1)
    return (ty * wb + tx).reshape(hs, ws), matched.copy()


def window_volume(fa: torch.Tensor, fb: torch.Tensor, centres: torch.Tensor, radius: int,
                  log_temperature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The windowed raw volume: log-probabilities cells-last (B, Na, W+1) of each receiver
    cell over the W = (2 radius + 1)^2 sender cells around its centre (row-major offsets,
    ``offsets``) and no match (last), from MAIN's negated L2 distances over its
    temperature; and the window cells' flat sender indices int64 (B, Na, W) (clipped to
    the grid; outside cells get ``OUTSIDE``). fa, fb float32 (B, K, Hs, Ws), centres
    int64 (B, Hs, Ws)."""
    b, k, hs, ws = fb.shape
    a = fa.flatten(2).transpose(1, 2)  # (B, Na, K)
    bf = fb.flatten(2)  # (B, K, M)
    dot = a @ bf  # (B, Na, M): one product; only the window's entries are read
    off = torch.from_numpy(offsets(radius)).to(centres.device)
    c = centres.flatten(1)
    cy, cx = c // ws, c % ws
    wy = cy[..., None] + off[:, 0]
    wx = cx[..., None] + off[:, 1]
    inside = (wy >= 0) & (wy < hs) & (wx >= 0) & (wx < ws)
    cells = wy.clamp(0, hs - 1) * ws + wx.clamp(0, ws - 1)  # (B, Na, W)
    a2 = (a * a).sum(-1, keepdim=True)
    b2 = (bf * bf).sum(1)  # (B, M)
    d2 = a2 + torch.gather(b2, 1, cells.flatten(1)).view_as(cells) \
        - 2 * torch.gather(dot, 2, cells)
    dist = d2.clamp_min(1e-12).sqrt()
    nm = a2.sqrt()
    scale = 1.0 / log_temperature.exp()
    logits = torch.cat([torch.where(inside, -dist * scale, torch.full_like(dist, OUTSIDE)),
                        -nm * scale], -1)
    return F.log_softmax(logits, -1), cells.masked_fill(~inside, -1)


class WindowSmoother(nn.Module):
    """The smoothing network over a windowed volume (see the module docstring)."""

    def __init__(self, radius: int = 8, width: int = 32) -> None:
        super().__init__()
        if not 1 <= radius <= 16:
            raise ConfigError(f"window radius must be in 1..16 cells, got {radius}")
        self.radius, self.width = int(radius), int(width)
        w = (2 * radius + 1) ** 2
        self.register_buffer("off_xy", torch.from_numpy(offsets(radius)[:, ::-1].copy())
                             .float(), persistent=False)  # (W, 2) (dx, dy)
        self.reduce = nn.Sequential(nn.Conv2d(w + 1, width, 1), nn.BatchNorm2d(width),
                                    nn.ReLU(inplace=True))
        _add_unet(self, width + 4 + CONTEXT, width)
        self.expand = nn.Conv2d(width, w + 1, 1)
        nn.init.zeros_(self.expand.weight)
        nn.init.zeros_(self.expand.bias)
        # (d mu_x, d mu_y, kappa, beta, delta)
        self.head = nn.Conv2d(width, 5, 1)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.copy_(torch.tensor([0.0, 0.0, -4.0, math.log(math.e - 1), 0.0]))

    def forward(self, log_p: torch.Tensor, context: torch.Tensor, grid: tuple[int, int]
                ) -> torch.Tensor:
        """Smoothed logits cells-last (B, Na, W+1) from the windowed raw volume ``log_p``
        (B, Na, W+1) and the per-cell ``context`` (B, Na, CONTEXT) over the receiver's
        ``grid`` (Hs, Ws)."""
        b, na, w1 = log_p.shape
        h, w = grid
        p = log_p.exp()
        match, nomatch = p[..., :-1], p[..., -1:]
        mass = match.sum(-1, keepdim=True).clamp_min(1e-6)
        xy = (match @ self.off_xy) / mass  # expected offset (dx, dy), cells
        entropy = -(p * log_p.clamp_min(math.log(1e-8))).sum(-1, keepdim=True)

        def grid_of(t):  # (B, Na, C) -> (B, C, Hs, Ws)
            return t.transpose(1, 2).reshape(b, -1, h, w)

        x0 = self.reduce(grid_of(p))
        y1 = _unet(self, self.enc1(torch.cat([x0, grid_of(torch.cat(
            [xy / self.radius, nomatch, entropy, context], -1))], 1)))
        o = self.head(y1).flatten(2).transpose(1, 2)  # (B, Na, 5)
        mu = xy + o[..., :2]
        kappa, beta = F.softplus(o[..., 2:3]), F.softplus(o[..., 3:4])
        e = self.expand(y1).flatten(2).transpose(1, 2)  # (B, Na, W+1)
        # -kappa |o - mu|^2 = -kappa (|o|^2 - 2 o.mu + |mu|^2), one product
        o2 = (self.off_xy ** 2).sum(-1)
        geo = -kappa * (o2 - 2 * mu @ self.off_xy.t() + (mu * mu).sum(-1, keepdim=True))
        z = beta * log_p.clamp_min(math.log(1e-6)) + e
        z = torch.cat([z[..., :-1] + geo, z[..., -1:] + o[..., 4:5]], -1)
        outside = log_p[..., :-1] <= OUTSIDE / 2
        return torch.cat([z[..., :-1].masked_fill(outside, OUTSIDE), z[..., -1:]], -1)


def targets(truth: torch.Tensor, centres: torch.Tensor, radius: int, grid_b: tuple[int, int]
            ) -> torch.Tensor:
    """Cross-entropy targets int64 (B, Na): the window offset class of each receiver cell's
    true sender cell (``truth`` int64 (B, Hs, Ws), the sender's cell count = no match),
    W for no match, -100 (ignored) where the true cell lies outside the window."""
    hb, wb = grid_b
    nm = hb * wb
    t = truth.flatten(1)
    c = centres.flatten(1)
    dy = t // wb - c // wb
    dx = t % wb - c % wb
    side = 2 * radius + 1
    inside = (dy.abs() <= radius) & (dx.abs() <= radius)
    cls = (dy + radius) * side + (dx + radius)
    w = side * side
    out = torch.where(inside, cls, torch.full_like(cls, -100))
    return torch.where(t == nm, torch.full_like(cls, w), out)


def context_of(score: np.ndarray, nomatch: np.ndarray, own: np.ndarray, dirty: np.ndarray
               ) -> np.ndarray:
    """float32 (Na, CONTEXT): the smoother's per-cell context (see CONTEXT)."""
    return np.stack([score.ravel(), nomatch.ravel(), own.ravel(), dirty.ravel()], 1
                    ).astype(np.float32)


@torch.no_grad()
def window_alignment(net: WindowSmoother, log_temperature: torch.Tensor, fa: np.ndarray,
                     fb: np.ndarray, first, dirty: np.ndarray):
    """The learned windowed alignment of a sender into a receiver's grid (an
    ``Alignment``): windows centred on the warp ``first`` (``window_centres``), the
    smoothed volume's argmax as the sender cell, its match mass 1 - p(no match) as the
    score and p(no match) as the no-match score (MAIN's ``selection="mass"``). fa, fb
    float32 (K, Hs, Ws), dirty bool (Hs, Ws) the receiver's dirt estimate."""
    from main_env.models.registration import Alignment

    grid_b = fb.shape[1:]
    nm = grid_b[0] * grid_b[1]
    matched = (first.index < nm) & (first.score > 0)
    centres, own = window_centres(first.index, matched, grid_b)
    ct = torch.from_numpy(centres)[None]
    log_p, cells = window_volume(torch.from_numpy(fa)[None], torch.from_numpy(fb)[None], ct,
                                 net.radius, log_temperature)
    ctx = torch.from_numpy(context_of(first.score, first.nomatch, own, dirty))[None]
    prob = net(log_p, ctx, first.index.shape).softmax(-1)[0]
    j = prob[:, :-1].argmax(-1)
    index = cells[0, torch.arange(cells.shape[1]), j].numpy().astype(np.int64)
    p_nm = prob[:, -1].numpy()
    shape = first.index.shape
    index = np.where(index >= 0, index, nm)
    return Alignment(index.reshape(shape), (1 - p_nm).astype(np.float32).reshape(shape),
                     p_nm.astype(np.float32).reshape(shape))


class WindowAligner:
    """``window_alignment`` with a smoother and MAIN's temperature bound: what
    ``models.registration.register`` calls as ``window(fa, fb, first, dirty)``."""

    def __init__(self, net: WindowSmoother, log_temperature: torch.Tensor) -> None:
        self.net, self.log_temperature = net.eval(), log_temperature.detach()

    def __call__(self, fa: np.ndarray, fb: np.ndarray, first, dirty: np.ndarray):
        return window_alignment(self.net, self.log_temperature, fa, fb, first, dirty)


#: The shipped windowed smoother's files (``learn/window.py`` writes them).
WEIGHTS = Path(__file__).parent / "weights" / "window-lite"


#: The windowed smoother's checkpoint format (``files.save_checkpoint_files``).
FORMAT = "main-env-window"


def save_window(net: WindowSmoother, path: str | os.PathLike, meta: dict) -> None:
    """``path``.safetensors and its record ``path``.json (radius, width and ``meta``)."""
    save_checkpoint_files(path, net, FORMAT, {"radius": net.radius, "width": net.width,
                                              **meta})


def load_window(path: str | os.PathLike | None = None) -> WindowSmoother:
    """A windowed smoother from ``path`` (default: the shipped one), in eval mode;
    ``CheckpointError`` names a missing, torn or mismatched checkpoint."""
    path = WEIGHTS if path is None else path
    meta = read_checkpoint_record(path, FORMAT, "windowed smoother",
                                  "train one with experiments/train_window.py")
    return load_checkpoint_weights(path, WindowSmoother(int(meta["radius"]),
                                                        int(meta["width"])),
                                   meta, "windowed smoother")
