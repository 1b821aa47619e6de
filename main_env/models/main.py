"""MAIN, the Multi-Agent Infilling Network (the paper's Method section), and its ablations.

Between ``encode`` and ``decode`` of a SegNet, for a primary A and each auxiliary B:

1. the dense L2 distance volume D_AB between every cell of f_A and every cell of f_B, and
   the no-match score d(f_A, 0) = |f_A|, concatenated to (Hs_A*Ws_A) x (Hs_B*Ws_B + 1);
2. a softmax over the negated volume (per A cell: a distribution over B's cells and
   "no match");
3. a convolutional encoder-decoder over that volume (spatial context over A's grid, the
   whole distribution per cell as its uncertainty) gives the smoothed correspondence
   logits, trained with cross-entropy against the ground truth (NO_MATCH is a class);
4. the argmax of the smoothed volume samples f_B into A's grid, and a hard per-cell
   selection keeps A's own feature where "no match" wins (see ``selection`` below);
5. with several auxiliaries, each is aligned, and each cell takes the auxiliary whose
   best match is the most confident (A's own feature where no auxiliary beats its
   no-match score).

Two smoother layouts (``MainConfig.smoother``; a checkpoint stores its own):

- ``"compact"`` (not yet the default: it has matched worse, see MainConfig):
  the volume holds *squared* L2 distances,
  so that -|a - b|^2 / T = (2 a.b - |b|^2 - |a|^2) / T and the whole volume is one matrix
  product with K + 1 inner channels (the common |a|^2 of a row, which is also the squared
  no-match distance, cancels against no-match's logit, fixed at 0). The smoothing network
  (``CompactSmoother``) reads the raw volume's maxima over 8 x 8 blocks of B's cells and
  its best cell, and predicts per A cell a coordinate prior, a weight of the cell's own
  appearance evidence and a no-match offset, four more inner channels of the same
  product (its speed against the dense layout: benchmarks/README.md, "MAIN"). The
  environment's path (``match(..., with_logits=False)``)
  never keeps a whole volume: two pairs at a time, one product and pass for the block
  maxima, one product and two passes for the argmax and the match mass.
- ``"dense"`` (the default; every checkpoint written before the option existed): L2 distances,
  and ``SmoothingNet`` reduces the Hs_B*Ws_B + 1 = 1025 channels with a 1x1 convolution
  to ``smooth_channels`` (64 lite, 128 full), runs a three-level U-Net, expands back and
  adds the result to the log of its input volume.

Two choices the paper leaves open, each a flag, both measured (experiments/results/README.md):

- ``selection``: the paper compares the best single match's score with the no-match
  score. Where a cell's own feature is noise, the smoothed distribution spreads its match
  mass over a few neighbouring cells while no-match is one class, so that rule almost
  never takes a peer (experiments/results/README.md, "What limits it, measured"). ``"mass"``
  (the default) compares the total match mass 1 - p(no match) with p(no match) and
  samples at the argmax; ``"best"`` is the literal rule.
- ``switches``: SegNet's decoder unpools with the encoder's max-pooling indices (its
  "switches"). Those of the two local stages come from the degraded image, and inside
  the noise they are noise, which costs a trained model a quarter of its degraded-region
  mIoU even with ground-truth alignment (experiments/results/README.md, "What limits it,
  measured"). ``"peer"`` (the default): a cell fed from a peer unpools with the peer's
  switches, sampled at the same matched cell as its feature (so a message carries the
  features plus 2 bits per channel and pooling window of the two local stages;
  env/comm.py counts them). ``"reset"``: a fixed position of each window; ``"own"``: the paper's
  literal SegNet (the receiver's own, noisy switches).

Ablations are flags: ``sim_loss=False`` (NoSimLoss: no correspondence loss; the smoothing
network then receives no gradient, since argmax sampling is not differentiable),
``smoothing=False`` (NoSmoothing: argmax of the raw volume; the correspondence loss then
trains the features through the raw volume), ``one_hot=True`` (OneHot: the raw volume is
made one-hot before smoothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from main_env.errors import ConfigError
from main_env.models.segnet import BackboneConfig, SegNet, check_images, check_inputs, normalize
from main_env.models.switches import peer_switches, reset_switches, switch_codes


class Match(NamedTuple):
    """One alignment per A cell (each (B, Hs, Ws)): B's best cell (int64 into B's
    cells), the match score, the no-match probability; the correspondence logits (B, M+1,
    Hs, Ws) where asked for, else None. The record ``match``, ``infer_match``, the
    alignment stores, the caches and the registered warps all hand on."""

    index: torch.Tensor
    score: torch.Tensor
    nomatch: torch.Tensor
    logits: torch.Tensor | None = None


class Fused(NamedTuple):
    """``MAIN.fuse``'s result: the fused features (B, K, Hs, Ws), the skips ``decode``
    unpools with, and each cell's source (B, Hs, Ws): 0 its own, j+1 auxiliary j."""

    features: torch.Tensor
    skips: list
    source: torch.Tensor


@dataclass(frozen=True)
class MainConfig:
    sim_loss: bool = True
    smoothing: bool = True
    one_hot: bool = False
    smooth_channels: int = 0  # 0: the layout's default width for the backbone size
    selection: str = "mass"  # "mass" (1 - p(no match) vs p(no match)) or "best" (paper)
    switches: str = "peer"  # pooling switches of peer-fed cells: "peer", "reset", "own"
    # "dense" (SmoothingNet over the whole L2 volume) or "compact" (CompactSmoother,
    # squared distances, one matrix product per volume: 3.6x faster a timestep, but it
    # has matched worse so far: 46 % of Sequence cells right against 62 % at the same
    # budget, experiments/results/README.md; dense stays the default until it matches as well).
    smoother: str = "dense"

    def __post_init__(self) -> None:
        if self.smoother not in SMOOTHERS:
            raise ConfigError(f"unknown smoother layout {self.smoother!r}; expected one of "
                              f"{SMOOTHERS}")
        if self.selection not in SELECTIONS:
            raise ConfigError(f"unknown selection rule {self.selection!r}; expected one of "
                              f"{SELECTIONS}")
        if self.switches not in SWITCHES:
            raise ConfigError(f"unknown switches {self.switches!r}; expected one of "
                              f"{SWITCHES}")


SELECTIONS = ("mass", "best")
SWITCHES = ("peer", "reset", "own")
SMOOTHERS = ("compact", "dense")
#: Default smoothing widths per (layout, backbone size).
SMOOTH_WIDTH = {("dense", "lite"): 64, ("dense", "full"): 128, ("compact", "lite"): 24,
                ("compact", "full"): 48}


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def _grid_xy(h: int, w: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(h*w, 2) (x, y) coordinates of a grid's cells in row-major order."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype, device=device),
                            torch.arange(w, dtype=dtype, device=device), indexing="ij")
    return torch.stack([xs.flatten(), ys.flatten()], 1)


def _add_unet(net: nn.Module, cin: int, width: int) -> None:
    """Give ``net`` the blocks ``_unet`` runs (enc1 reads ``cin`` channels)."""
    net.enc1 = _block(cin, width)
    net.enc2 = _block(width, 2 * width)
    net.enc3 = _block(2 * width, 2 * width)
    net.bottom = _block(2 * width, 2 * width)
    net.dec3 = _block(4 * width, 2 * width)
    net.dec2 = _block(4 * width, width)
    net.dec1 = _block(2 * width, width)


def _unet(net: nn.Module, x1: torch.Tensor) -> torch.Tensor:
    """The three-level U-Net both smoothers share, from the first level's output ``x1``
    (B, width, Hs, Ws) to the last decoder level's, same shape: ``net``'s enc2, enc3,
    bottom, dec3, dec2 and dec1 blocks."""
    x2 = net.enc2(F.max_pool2d(x1, 2))
    x3 = net.enc3(F.max_pool2d(x2, 2))
    x4 = net.bottom(F.max_pool2d(x3, 2))
    y3 = net.dec3(torch.cat([F.interpolate(x4, size=x3.shape[-2:]), x3], 1))
    y2 = net.dec2(torch.cat([F.interpolate(y3, size=x2.shape[-2:]), x2], 1))
    return net.dec1(torch.cat([F.interpolate(y2, size=x1.shape[-2:]), x1], 1))


class SmoothingNet(nn.Module):
    """Encoder-decoder over a (B, M+1, Hs, Ws) correspondence volume -> logits, same shape.

    Input per A cell: the volume reduced to ``width`` channels (1x1 conv), plus four
    summaries of its distribution (the expected B-cell coordinates, the no-match
    probability and the entropy: the per-cell uncertainty). A three-level U-Net adds
    spatial context. Output: the log of the input volume (a residual), plus a learned
    correction of every channel (1x1 conv back to M+1), plus a coordinate term
    ``-kappa * |c - mu|^2`` over B's cells c around a predicted B coordinate ``mu`` (in
    cells) with a predicted sharpness ``kappa``. The coordinate term is what lets the
    network infill a correspondence for a cell whose own feature is noise: it propagates
    and extrapolates its neighbours' matches, which a per-channel 1x1 map cannot express.
    """

    def __init__(self, channels_in: int, width: int, grid: tuple[int, int]) -> None:
        super().__init__()

        self.register_buffer("cell_xy", _grid_xy(*grid), persistent=False)
        self.reduce = nn.Sequential(nn.Conv2d(channels_in, width, 1), nn.BatchNorm2d(width),
                                    nn.ReLU(inplace=True))
        _add_unet(self, width + 4, width)
        self.expand = nn.Conv2d(width, channels_in, 1)
        nn.init.zeros_(self.expand.weight)  # start as the identity on the raw volume
        nn.init.zeros_(self.expand.bias)
        self.coord = nn.Conv2d(width, 3, 1)  # (d mu_x, d mu_y, log kappa)
        nn.init.zeros_(self.coord.weight)
        with torch.no_grad():
            self.coord.bias.copy_(torch.tensor([0.0, 0.0, -4.0]))

    def forward(self, log_p: torch.Tensor, grid: tuple[int, int],
                volume: torch.Tensor | None = None) -> torch.Tensor:
        """Smoothed correspondence logits, cells-last: (B, Na, M+1) from the raw volume's
        log-probabilities ``log_p`` (B, Na, M+1) over A's ``grid`` (Hs, Ws) of Na cells.

        ``volume`` overrides the probabilities the network reads (OneHot passes its
        one-hot volume; the residual is then the log of that volume). Everything that
        touches all M+1 channels is a matrix product in this layout, with no transposes:
        the 1x1 convolutions are linear maps, and the channel correction, the coordinate
        term and the residual are one ``baddbmm`` (the coordinate term expanded as
        |c - mu|^2 = |c|^2 - 2 c.mu + |mu|^2 is linear in per-cell coefficients).
        """
        b, na, m1 = log_p.shape
        h, w = grid
        floor = math.log(1e-6)
        onehot_input = volume is not None
        if volume is None:
            volume = log_p.exp()
            residual = log_p.clamp_min(floor)
        else:
            residual = volume.clamp_min(1e-6).log()
        match = volume[..., :-1]
        nomatch = volume[..., -1:]
        mass = match.sum(-1, keepdim=True).clamp_min(1e-6)
        xy = (match @ self.cell_xy) / mass  # (B, Na, 2) expected B cell
        logs = residual if onehot_input else log_p.clamp_min(math.log(1e-8))
        entropy = -torch.linalg.vecdot(volume, logs, dim=-1)[..., None]
        stats = torch.cat([xy, nomatch, entropy], -1)  # (B, Na, 4)
        conv = self.reduce[0]
        reduced = F.linear(volume, conv.weight.view(conv.out_channels, m1), conv.bias)

        def grid_of(t):  # (B, Na, C) -> (B, C, Hs, Ws)
            return t.transpose(1, 2).reshape(b, -1, h, w)

        x0 = self.reduce[2](self.reduce[1](grid_of(reduced)))
        y1 = _unet(self, self.enc1(torch.cat([x0, grid_of(stats)], 1)))
        c = self.coord(y1).flatten(2).transpose(1, 2)  # (B, Na, 3)
        mu = xy + c[..., :2]  # predicted B coordinate, cells
        kappa = F.softplus(c[..., 2:3])
        # One product gives expand(y1) + coordinate term, with per-cell coefficients
        # [y1, 1, 2 kappa mu, -kappa, -kappa |mu|^2] against the rows
        # [W_expand, b_expand, c (x, y), |c|^2, 1] (the last two zero at no-match).
        coef = torch.cat([y1.flatten(2).transpose(1, 2), torch.ones_like(kappa),
                          2 * kappa * mu, -kappa, -kappa * (mu ** 2).sum(-1, keepdim=True)],
                         -1)
        return torch.baddbmm(residual, coef, self._rows(m1).expand(b, -1, -1))

    def _rows(self, m1: int) -> torch.Tensor:
        """(width + 5, M+1): the rows the per-cell coefficients multiply (see forward)."""
        w = self.expand.weight.view(m1, -1).t()
        xy = self.cell_xy.t()  # (2, M)
        pad = xy.new_zeros(1, 1)
        c2 = (self.cell_xy ** 2).sum(1)[None]
        geo = torch.cat([torch.cat([xy, c2, torch.ones_like(c2)], 0),
                         torch.cat([pad, pad, pad, pad], 0)], 1)  # (4, M+1)
        return torch.cat([w, self.expand.bias[None], geo], 0)


class CompactSmoother(nn.Module):
    """The smoothing network of the ``compact`` layout: context and uncertainty read from a
    coarse view of the volume, the correction applied to the full one as a few matrix
    rows.

    Input per A cell, from the raw volume s (relative to no-match): s max-pooled over
    ``bins`` x ``bins`` blocks of B's cells (log-probabilities over those blocks and
    no-match: the cell's uncertainty), the expected B coordinate under them, the no-match
    probability and entropy, and the raw volume's own best cell (its coordinate and its
    probability against no-match). A three-level U-Net over A's grid adds spatial context
    and predicts, per A cell, a B coordinate ``mu`` (cells: a learned blend of the best
    cell and the expected coordinate, plus an offset), a sharpness ``kappa``, a weight
    ``beta`` of the cell's own appearance evidence and a no-match offset ``delta``. The
    smoothed logits of B cell j (no-match fixed at 0, the softmax's reference) are

        z_j = beta * (|a|^2 - |a - b_j|^2) / T  -  kappa * |c_j - mu|^2  -  delta,

    linear in B's rows [b_j, |b_j|^2, c_j, |c_j|^2, 1], so the whole smoothed volume is
    one batched matrix product with K + 5 inner channels (``MAIN._compact_terms``).
    ``beta`` lets a cell whose feature is noise drop its own matches and follow the
    coordinate its neighbours imply; at initialisation beta = 1, kappa ~ 0, delta = 0:
    the raw volume.
    """

    def __init__(self, width: int, grid: tuple[int, int], bins: int = 8) -> None:
        super().__init__()

        hb, wb = grid
        # Blocks per axis: ``bins`` where it divides the grid, else every cell its own.
        self.blocks = tuple(min(bins, n) if n % min(bins, n) == 0 else n for n in grid)
        self.grid = grid
        ry, rx = hb // self.blocks[0], wb // self.blocks[1]
        self.register_buffer("cell_xy", _grid_xy(hb, wb), persistent=False)  # (M, 2)
        by, bx = torch.meshgrid(torch.arange(self.blocks[0]), torch.arange(self.blocks[1]),
                                indexing="ij")
        base = (by * ry * wb + bx * rx).flatten()  # each block's first cell
        dy, dx = torch.meshgrid(torch.arange(ry), torch.arange(rx), indexing="ij")
        self.register_buffer("block_base", base, persistent=False)
        self.register_buffer("block_cells", (dy * wb + dx).flatten(), persistent=False)
        self.register_buffer("block_xy", torch.stack([bx * rx + (rx - 1) / 2,
                                                      by * ry + (ry - 1) / 2], -1)
                             .flatten(0, 1).float(), persistent=False)  # (blocks, 2)
        cin = self.blocks[0] * self.blocks[1] + 1 + 4 + 3
        self.inp = nn.Sequential(nn.Conv2d(cin, width, 1), nn.BatchNorm2d(width),
                                 nn.ReLU(inplace=True))
        # Three levels, as the dense smoother's: a degraded rectangle is up to 19 cells
        # wide, and its middle infills from context about 10 cells away.
        _add_unet(self, width, width)
        # (d mu_x, d mu_y, kappa, beta, delta, blend of best cell vs expected coordinate)
        self.head = nn.Conv2d(width, 6, 1)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.copy_(torch.tensor([0.0, 0.0, -4.0, math.log(math.e - 1), 0.0,
                                               0.0]))

    def summarize(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The raw volume s (B, Na, M), logits relative to no-match -> (block maxima
        (B, Na, blocks), best cell index (B, Na) int64, its logit (B, Na)): one pass over
        s for the block maxima, then a gather of the best block's cells."""
        b, na, _ = s.shape
        (hb, wb), (bh, bw) = self.grid, self.blocks
        # rows of a block first (a reduction across rows reads s in long contiguous runs,
        # 3x faster than over each block's few columns first), then its columns
        rows = s.view(b, na, bh, hb // bh, wb).amax(3)  # (B, Na, bh, Wb)
        blocks = rows.view(b, na, bh, bw, wb // bw).amax(-1).flatten(2)  # (B, Na, bh*bw)
        k = blocks.argmax(-1)
        cells = self.block_base[k][..., None] + self.block_cells  # (B, Na, ry*rx)
        val, j = torch.gather(s, 2, cells).max(-1)
        return blocks, torch.gather(cells, 2, j[..., None])[..., 0], val

    def forward(self, blocks: torch.Tensor, best: torch.Tensor, best_logit: torch.Tensor
                ) -> torch.Tensor:
        """``summarize``'s outputs over A's grid -> per A cell (B, Na, 5): mu_x, mu_y
        (B cells), kappa >= 0, beta >= 0, delta."""
        b, na, _ = blocks.shape
        log_q = F.log_softmax(torch.cat([blocks, torch.zeros_like(blocks[..., :1])], -1), -1)
        q = log_q.exp()
        nomatch = q[..., -1:]
        mass = (1.0 - nomatch).clamp_min(1e-6)
        xy = (q[..., :-1] @ self.block_xy) / mass  # (B, Na, 2) expected B coordinate
        entropy = -(q * log_q).sum(-1, keepdim=True)
        peak = self.cell_xy[best]  # (B, Na, 2)
        x = torch.cat([log_q, xy, nomatch, entropy, peak, torch.sigmoid(best_logit)[..., None]],
                      -1).transpose(1, 2).reshape(b, -1, *self.grid)
        o = self.head(_unet(self, self.enc1(self.inp(x)))).flatten(2).transpose(1, 2)  # (B, Na, 6)
        g = torch.sigmoid(o[..., 5:6])
        mu = g * peak + (1 - g) * xy + o[..., :2]
        return torch.cat([mu, F.softplus(o[..., 2:4]), o[..., 4:5]], -1)


class MAIN(nn.Module):
    """SegNet with the MAIN module at the insertion point (any number of auxiliaries)."""

    def __init__(self, backbone: BackboneConfig, cfg: MainConfig, grid: tuple[int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = SegNet(backbone)
        self.grid = grid
        m = grid[0] * grid[1]
        width = cfg.smooth_channels or SMOOTH_WIDTH[(cfg.smoother, backbone.size)]
        self.smoother = None
        if cfg.smoothing:
            self.smoother = (CompactSmoother(width, grid) if cfg.smoother == "compact"
                             else SmoothingNet(m + 1, width, grid))
        # A learnable temperature of the distance softmax (features set their own scale).
        self.log_temperature = nn.Parameter(torch.zeros(()))

    @property
    def no_match(self) -> int:
        return self.grid[0] * self.grid[1]

    # ---- the stages a drone runs -------------------------------------------------------
    def encode(self, image: torch.Tensor):
        """uint8 (B, 3, H, W) -> (f float32 (B, K, Hs, Ws), skips)."""
        check_images(image, "image", 3, getattr(self, "image_size", None))
        return self.net.encode(normalize(image))

    def raw_volume(self, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
        """(B, K, Hs, Ws) x (B, K, Hs, Ws) -> log-probabilities, cells-last (B, Na, M+1):
        each of A's Na cells over B's M cells and no-match (softmax of the negated
        distance volume). The no-match score d(f_A, 0) is the distance to a zero cell, so
        one ``cdist`` against B's cells plus a zero row gives the whole volume."""
        a = fa.flatten(2).transpose(1, 2)  # (B, Na, K)
        bb = fb.flatten(2).transpose(1, 2)  # (B, M, K)
        bb = torch.cat([bb, bb.new_zeros(bb.shape[0], 1, bb.shape[2])], 1)
        dist = torch.cdist(a, bb)  # (B, Na, M+1) L2 distances, no-match last
        scale = -1.0 / self.log_temperature.exp()
        # In place only without autograd: cdist's backward needs its output.
        logits = dist.mul_(scale) if not torch.is_grad_enabled() else dist * scale
        return F.log_softmax(logits, dim=2)

    def correspondence_logits(self, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
        """The (smoothed, unless NoSmoothing) correspondence logits, cells-last
        (B, Na, M+1). In the compact layout they are relative to no-match (its logit is
        0); a softmax over the last axis gives the same distribution either way."""
        if self.cfg.smoother == "compact":
            return self._compact_logits(fa, fb)
        log_p = self.raw_volume(fa, fb)
        if self.smoother is None:
            return log_p
        onehot = None
        if self.cfg.one_hot:
            onehot = F.one_hot(log_p.argmax(-1), log_p.shape[-1]).to(log_p.dtype)
        return self.smoother(log_p, tuple(fa.shape[-2:]), onehot)

    def grid_logits(self, logits: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """Cells-last (B, Na, M+1) -> (B, M+1, Hs, Ws), a view (the layout losses use)."""
        return logits.transpose(1, 2).unflatten(2, grid)

    def _raw_terms(self, fa: torch.Tensor, fb: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """The raw squared-distance volume as one product: (lhs (B, Na, K+1), rhs
        (B, K+1, M)) with ``lhs @ rhs`` = (|a|^2 - |a - b_j|^2) / T, each B cell's logit
        relative to no-match's (whose distance is |a|)."""
        a = fa.flatten(2).transpose(1, 2)  # (B, Na, K)
        fbf = fb.flatten(2)  # (B, K, M)
        scale = 1.0 / self.log_temperature.exp()
        lhs = torch.cat([(2 * scale) * a, -scale * torch.ones_like(a[..., :1])], -1)
        rows = torch.cat([fbf, (fbf * fbf).sum(1, keepdim=True)], 1)
        # stored (B, M, K+1): the product reads it as a transposed operand, the faster
        # layout for a small inner dimension
        return lhs, rows.transpose(1, 2).contiguous().transpose(1, 2)

    def _smoother_out(self, summary, b: int, na: int, device) -> torch.Tensor:
        """(B, Na, 5) mu, kappa, beta, delta: the smoother's, or the raw volume's (beta 1,
        no prior) without one. OneHot reads the one-hot summary (no uncertainty)."""
        if self.smoother is None:
            out = torch.zeros(b, na, 5, device=device)
            out[..., 3] = 1.0
            return out
        blocks, best, best_logit = summary
        if self.cfg.one_hot:  # relative to no-match: +L at the winner, else 0 / -L
            big = -math.log(1e-6)
            wins = (best_logit > 0)[..., None]
            hard = F.one_hot(blocks.argmax(-1), blocks.shape[-1]).to(blocks.dtype)
            out = self.smoother(torch.where(wins, big * hard, torch.full_like(hard, -big)),
                                best, torch.where(wins[..., 0], big, -big))
            return torch.cat([out[..., :3], torch.zeros_like(out[..., 3:4]), out[..., 4:]], -1)
        return self.smoother(blocks, best, best_logit)

    def _compact_terms(self, fa: torch.Tensor, raw: tuple[torch.Tensor, torch.Tensor],
                       out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The compact layout's smoothed volume as one product: (lhs (B, Na, K+5), rhs
        (B, K+5, M)) with ``lhs @ rhs`` the smoothed logits of B's cells (no-match's is
        0; ``CompactSmoother``), from the raw volume's terms (``_raw_terms``) and the
        smoother's per-cell ``out`` (B, Na, 5)."""
        lhs_raw, rhs_raw = raw
        mu, kappa, beta, delta = out[..., :2], out[..., 2:3], out[..., 3:4], out[..., 4:5]
        b = fa.shape[0]
        xy = _grid_xy(*fa.shape[-2:], fa.dtype, fa.device).t()[None].expand(b, -1, -1)
        geo = torch.cat([xy, (xy * xy).sum(1, keepdim=True), torch.ones_like(xy[:, :1])], 1)
        lhs = torch.cat([beta * lhs_raw, 2 * kappa * mu, -kappa,
                         -kappa * (mu * mu).sum(-1, keepdim=True) - delta], -1)
        rhs = torch.cat([rhs_raw, geo], 1)
        return lhs, rhs.transpose(1, 2).contiguous().transpose(1, 2)

    def _summary(self, raw: tuple[torch.Tensor, torch.Tensor], chunk: int | None = None):
        """The smoother's summary of the raw volume given by its terms (``_raw_terms``;
        ``CompactSmoother.summarize``), or None without a smoother; ``chunk`` pairs at a
        time (never keeping every volume)."""
        if self.smoother is None:
            return None
        lhs, rhs = raw
        n = lhs.shape[0]
        step = chunk or n
        parts = [self.smoother.summarize(torch.bmm(lhs[i:i + step], rhs[i:i + step]))
                 for i in range(0, n, step)]
        return tuple(torch.cat(t) for t in zip(*parts, strict=True))

    def _compact_logits(self, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
        b, na = fa.shape[0], fa.shape[2] * fa.shape[3]
        raw = self._raw_terms(fa, fb)
        summary = self._summary(raw)
        lhs, rhs = self._compact_terms(fa, raw, self._smoother_out(summary, b, na, fa.device))
        z = torch.bmm(lhs, rhs)
        if self.cfg.one_hot and self.smoother is not None:
            # OneHot: the appearance term is the raw volume made one-hot (0 at its best
            # cell, log 1e-6 elsewhere; relative to no-match, which is 0 where it wins).
            best, best_logit = summary[1], summary[2]
            big = -math.log(1e-6)
            hot = torch.zeros_like(z).scatter_(2, best[..., None], big)
            wins = (best_logit > 0)[..., None]  # the best cell beats no-match
            z = z + torch.where(wins, hot, torch.full_like(hot, -big))
        return torch.cat([z, torch.zeros_like(z[..., :1])], -1)  # no-match: 0

    # ---- inference at fixed batch sizes (the environment, its tables, the runtime) -----
    # CPU kernels choose their algorithm and blocking by batch size, so an image's result
    # would depend on how many others it was batched with (docs/environment.md gives the
    # measured case). Inference therefore runs in chunks of a fixed size, the last padded
    # with copies of its final item; at a fixed size the results are the same whatever
    # the companions and positions (tests/test_outcomes.py). What a frame, pair or job
    # gives is then a function of it alone (on a given machine and thread count), which
    # caches, stores and outcome tables rely on. Sizes: the fastest per item on 2 cores
    # (benchmarks/README.md, "MAIN").
    CHUNK = {"encode": 4, "match": 1, "decode": 4}

    @staticmethod
    def _chunks(x: torch.Tensor, size: int) -> tuple[torch.Tensor, int]:
        extra = -x.shape[0] % size
        return (torch.cat([x, x[-1:].expand(extra, *x.shape[1:])]) if extra else x,
                x.shape[0])

    @torch.no_grad()
    def infer_encode(self, image: torch.Tensor):
        """``encode`` at the fixed batch size (see CHUNK)."""
        k = self.CHUNK["encode"]
        x, b = self._chunks(image, k)
        outs = [self.encode(x[i:i + k]) for i in range(0, len(x), k)]
        f = torch.cat([o[0] for o in outs])[:b]
        skips = [(torch.cat([o[1][s][0] for o in outs])[:b], outs[0][1][s][1])
                 for s in range(len(outs[0][1]))]
        return f, skips

    @torch.no_grad()
    def infer_match(self, fa: torch.Tensor, fb: torch.Tensor):
        """``match(fa, fb, with_logits=False)`` at the fixed batch size: a ``Match``
        without logits."""
        k = self.CHUNK["match"]
        a, b = self._chunks(fa, k)
        c, _ = self._chunks(fb, k)
        outs = [self.match(a[i:i + k], c[i:i + k], with_logits=False)
                for i in range(0, len(a), k)]
        return Match(*(torch.cat([o[j] for o in outs])[:b] for j in range(3)))

    @torch.no_grad()
    def infer_decode(self, f: torch.Tensor, skips) -> torch.Tensor:
        """``decode`` at the fixed batch size."""
        k = self.CHUNK["decode"]
        x, b = self._chunks(f, k)
        padded = [(self._chunks(i, k)[0], size) for i, size in skips]
        outs = [self.decode(x[j:j + k], [(i[j:j + k], size) for i, size in padded])
                for j in range(0, len(x), k)]
        return torch.cat(outs)[:b]

    def match(self, fa: torch.Tensor, fb: torch.Tensor, with_logits: bool = True):
        """Per A cell, B's best cell: a ``Match`` (index (B, Hs, Ws) int64 into B's cells,
        match score (B, Hs, Ws), no-match probability (B, Hs, Ws), corr logits
        (B, M+1, Hs, Ws), or None when ``with_logits`` is False). The match score is the
        best cell's probability (``selection="best"``) or the total match mass
        1 - p(no match) (``"mass"``). Without logits and without autograd, the compact
        layout never keeps a whole volume: it runs a few pairs at a time and reads each
        volume once for its argmax and once for its mass."""
        grid = tuple(fa.shape[-2:])
        m = self.no_match
        if (not with_logits and not torch.is_grad_enabled() and self.cfg.smoother == "compact"
                and not self.cfg.one_hot):
            return self._match_streaming(fa, fb, grid)
        logits = self.correspondence_logits(fa, fb)
        lse = torch.logsumexp(logits, -1)
        top, index = logits[..., :m].max(-1)
        nomatch = (logits[..., m] - lse).exp()
        best = 1.0 - nomatch if self.cfg.selection == "mass" else (top - lse).exp()
        return Match(index.unflatten(1, grid), best.unflatten(1, grid),
                     nomatch.unflatten(1, grid),
                     self.grid_logits(logits, grid) if with_logits else None)

    #: Pairs per chunk of ``_match_streaming``: a few volumes (4 MB each at 128 px) stay
    #: in cache between the product and the two reductions.
    STREAM_CHUNK = 2

    def _match_streaming(self, fa: torch.Tensor, fb: torch.Tensor, grid):
        b, na = fa.shape[0], fa.shape[2] * fa.shape[3]
        raw = self._raw_terms(fa, fb)
        summary = self._summary(raw, self.STREAM_CHUNK)
        lhs, rhs = self._compact_terms(fa, raw, self._smoother_out(summary, b, na, fa.device))
        out = []
        for i in range(0, lhs.shape[0], self.STREAM_CHUNK):
            z = torch.bmm(lhs[i:i + self.STREAM_CHUNK], rhs[i:i + self.STREAM_CHUNK])
            top, index = _argmax_rows(z, tuple(fb.shape[-2:]))
            shift = top.clamp_min(0.0)  # the row's max, no-match included
            if float(shift.max()) > 60.0:  # exp would overflow: shift each row first
                z.sub_(shift[..., None])
            else:
                shift = torch.zeros_like(shift)
            nm = torch.exp(-shift)
            total = z.exp_().sum(-1) + nm  # sum of exp(z - shift), no-match included
            nomatch = nm / total
            best = 1.0 - nomatch if self.cfg.selection == "mass" else \
                torch.exp(top - shift) / total
            out.append((index, best, nomatch))
        index, best, nomatch = (torch.cat(t) for t in zip(*out, strict=True))
        return Match(index.unflatten(1, grid), best.unflatten(1, grid),
                     nomatch.unflatten(1, grid))

    @staticmethod
    def gather(fb: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Sample fb (B, K, Hs, Ws) at ``index`` (B, Hs_A, Ws_A) -> (B, K, Hs_A, Ws_A)."""
        b, k = fb.shape[:2]
        flat = index.flatten(1)
        out = torch.gather(fb.flatten(2), 2, flat.unsqueeze(1).expand(b, k, flat.shape[1]))
        return out.view(b, k, *index.shape[1:])

    def align(self, fa: torch.Tensor, fb: torch.Tensor, with_logits: bool = True):
        """Sample f_B into A's grid. Returns (aligned (B, K, Hs, Ws), best-match probability
        (B, Hs, Ws), no-match probability (B, Hs, Ws), corr logits (B, M+1, Hs, Ws) or
        None without ``with_logits``)."""
        index, best, nomatch, logits = self.match(fa, fb, with_logits)
        return self.gather(fb, index), best, nomatch, logits

    @staticmethod
    def select(fa: torch.Tensor, aligned: list[torch.Tensor], best: list[torch.Tensor],
               nomatch: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Hard per-cell selection among A's own feature and the aligned auxiliaries.

        Returns (fused (B, K, Hs, Ws), source (B, Hs, Ws) int64: 0 = own, j+1 = aux j).
        """
        if not aligned:
            return fa, torch.zeros(fa.shape[0], *fa.shape[-2:], dtype=torch.long,
                                   device=fa.device)
        best_s = torch.stack(best, 1)  # (B, J, Hs, Ws)
        stack = torch.stack(aligned, 1)  # (B, J, K, Hs, Ws)
        # A peer whose aligned feature is not finite (a corrupt message) is never chosen.
        finite = torch.isfinite(stack).all(2) & torch.isfinite(best_s)
        best_s = torch.where(finite, best_s, torch.full_like(best_s, -1.0))
        margin = torch.where(finite, best_s - torch.stack(nomatch, 1),
                             torch.full_like(best_s, -1.0))
        score, j = best_s.masked_fill(margin <= 0, -1.0).max(1)
        use = score > 0
        k = fa.shape[1]
        pick = torch.gather(stack, 1, j[:, None, None].expand(-1, 1, k, -1, -1)).squeeze(1)
        fused = torch.where(use[:, None], pick, fa)
        return fused, torch.where(use, j + 1, torch.zeros_like(j))

    def decode(self, f: torch.Tensor, skips) -> torch.Tensor:
        """Decode features f (B, K, Hs, Ws) with ``skips`` (as ``fuse`` returns them)."""
        return self.net.decode(f, skips)

    def fuse(self, fa: torch.Tensor, skips, aligned: list[torch.Tensor],
             best: list[torch.Tensor], nomatch: list[torch.Tensor],
             peer_codes=None) -> Fused:
        """MAIN's fusion after alignment, the one path training (``forward``), the
        environment and the swarm runtime (``env.perception.fuse``) all take: the hard
        per-cell selection among A's own feature and the ``aligned`` auxiliaries, then,
        on the peer-fed cells, the pooling switches the decoder will use (``switches``):
        the sampled peers' ``peer_codes`` (per local stage, int64 (B, V, C, h, w) window
        offsets, from ``align_codes``; "peer"), a fixed position ("reset"), or A's own.
        ``peer_codes`` may be a zero-argument function returning them: it is called only
        if some cell is peer-fed, so a step that fuses nothing gathers no switches.

        Returns a ``Fused``: the fused features (B, K, Hs, Ws), the skips for ``decode``,
        and the source (B, Hs, Ws): 0 = own, j+1 = auxiliary j."""
        fused, source = self.select(fa, aligned, best, nomatch)
        if (source > 0).any():
            if self.cfg.switches == "reset":
                skips = reset_switches(skips, source > 0)
            elif self.cfg.switches == "peer" and peer_codes is not None:
                codes = peer_codes() if callable(peer_codes) else peer_codes
                skips = peer_switches(skips, source, codes)
        return Fused(fused, skips, source)

    @staticmethod
    def align_codes(skips, index: torch.Tensor) -> list[torch.Tensor]:
        """A sender's local-stage switches (``skips`` of its encoder, batch B) sampled into
        the receiver's grid at ``index`` (B, Hs, Ws): per stage int64 (B, C, h, w) window
        offsets 0..3 (see ``gather_codes``)."""
        return MAIN.gather_codes([switch_codes(i, size) for i, size in skips], index)

    @staticmethod
    def gather_codes(codes: list[torch.Tensor], index: torch.Tensor) -> list[torch.Tensor]:
        """Per stage, switch codes (B, C, h, w) sampled at ``index`` (B, Hs, Ws): a feature
        cell covers r x r stage cells (r = h / Hs), and each takes the matched cell's stage
        cell at the same position within it."""
        out = []
        hs, ws = index.shape[-2:]
        for c in codes:
            b, ch, h, w = c.shape
            r = h // hs
            py = (index // ws).repeat_interleave(r, 1).repeat_interleave(r, 2)
            px = (index % ws).repeat_interleave(r, 1).repeat_interleave(r, 2)
            within = torch.arange(h, device=c.device) % r
            src = (py * r + within.view(1, h, 1)) * w + px * r + within.view(1, 1, w)
            flat = src.flatten(1)[:, None].expand(b, ch, -1)
            out.append(torch.gather(c.flatten(2), 2, flat).view(b, ch, h, w))
        return out

    # ---- the whole thing, for training and evaluation ----------------------------------
    def forward(self, primary: torch.Tensor, aux: torch.Tensor | None = None,
                forced_corr: torch.Tensor | None = None) -> dict:
        """primary uint8 (B, 3, H, W); aux uint8 (B, 3, H, W) or (B, V, 3, H, W) or None.

        Returns logits (B, classes, H, W), corr_logits (B, V, M+1, Hs, Ws) and source
        (B, Hs, Ws). With no auxiliary the output equals the local model's.
        ``forced_corr`` (training only, scheduled teacher forcing): int64 (B, V, Hs, Ws)
        ground-truth correspondences, or -1 for samples that use the predicted ones; a
        forced sample samples and selects with the ground truth (the correspondence
        logits and their loss are unchanged).
        """
        check_inputs(self, primary, aux)
        fa, skips = self.encode(primary)
        if aux is None or aux.numel() == 0:
            return {"logits": self.decode(fa, skips), "corr_logits": None,
                    "source": torch.zeros(fa.shape[0], *fa.shape[-2:], dtype=torch.long)}
        if aux.dim() == 4:
            aux = aux[:, None]
        b, v = aux.shape[:2]
        fb, skb = self.encode(aux.flatten(0, 1))  # all auxiliaries in one batch
        fb = fb.view(b, v, *fb.shape[1:])
        fa_rep = fa[:, None].expand(-1, v, -1, -1, -1).flatten(0, 1)
        index, best, nomatch, logits = self.match(fa_rep, fb.flatten(0, 1))
        if forced_corr is not None:
            forced = forced_corr.flatten(0, 1)
            on = (forced[:, :1, :1] >= 0).expand_as(forced)
            m = self.no_match
            index = torch.where(on, forced.clamp(0, m - 1), index)
            hit = (forced != m).float()
            best = torch.where(on, hit, best)
            nomatch = torch.where(on, 1.0 - hit, nomatch)
        aligned = self.gather(fb.flatten(0, 1), index)
        split = [t.unflatten(0, (b, v)) for t in (aligned, best, nomatch, logits)]

        def codes():  # the peers' switches, gathered only if a cell is peer-fed
            return [c.unflatten(0, (b, v)) for c in self.align_codes(skb, index)]

        fused, dec_skips, source = self.fuse(fa, skips, *(list(t.unbind(1))
                                                          for t in split[:3]), codes)
        return {"logits": self.decode(fused, dec_skips), "corr_logits": split[3],
                "source": source}


def _argmax_rows(z: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(max, argmax) over the last axis of ``z`` (..., Hb*Wb), in two levels: the max of
    each of the Hb rows (one vectorised pass over z), then the argmax within the best
    row (``torch.max`` with indices over the whole axis is about 4x slower on CPU). The
    index is the first maximum in row-major order, as a flat argmax's would be."""
    hb, wb = grid if z.shape[-1] == grid[0] * grid[1] else (1, z.shape[-1])
    view = z.unflatten(-1, (hb, wb))
    top, ry = view.amax(-1).max(-1)  # (...,)
    row = torch.gather(view, -2, ry[..., None, None].expand(*ry.shape, 1, wb)).squeeze(-2)
    return top, ry * wb + row.argmax(-1)
