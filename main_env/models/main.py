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
   selection keeps A's own feature where "no match" wins;
5. with several auxiliaries, each is aligned, and each cell takes the auxiliary whose
   best match is the most confident (A's own feature where no auxiliary beats its
   no-match score).

The smoothing network sees Hs_B*Ws_B + 1 = 1025 channels at 128 px. To keep its cost sane
it first reduces them with a 1x1 convolution to ``smooth_channels`` (64 for lite, 128 for
full), runs a two-level U-Net at that width, expands back with a 1x1 convolution, and adds
the result to the log of its input volume (a residual: the network learns corrections to
the raw matches instead of re-deriving them; about 0.3 GFLOP per pair for lite).

Ablations are flags: ``sim_loss=False`` (NoSimLoss: no correspondence loss; the smoothing
network then receives no gradient, since argmax sampling is not differentiable),
``smoothing=False`` (NoSmoothing: argmax of the raw volume; the correspondence loss then
trains the features through the raw volume), ``one_hot=True`` (OneHot: the raw volume is
made one-hot before smoothing).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from main_env.models.segnet import BackboneConfig, SegNet, check_images, check_inputs, normalize


@dataclass(frozen=True)
class MainConfig:
    sim_loss: bool = True
    smoothing: bool = True
    one_hot: bool = False
    smooth_channels: int = 0  # 0: 64 for lite, 128 for full


class SmoothingNet(nn.Module):
    """Encoder-decoder over a (B, M+1, Hs, Ws) correspondence volume -> logits, same shape."""

    def __init__(self, channels_in: int, width: int) -> None:
        super().__init__()

        def block(cin, cout):
            return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout),
                                 nn.ReLU(inplace=True))

        self.reduce = nn.Sequential(nn.Conv2d(channels_in, width, 1), nn.BatchNorm2d(width),
                                    nn.ReLU(inplace=True))
        self.enc1 = block(width, width)
        self.enc2 = block(width, 2 * width)
        self.bottom = block(2 * width, 2 * width)
        self.dec2 = block(4 * width, width)
        self.dec1 = block(2 * width, width)
        self.expand = nn.Conv2d(width, channels_in, 1)
        nn.init.zeros_(self.expand.weight)  # start as the identity on the raw volume
        nn.init.zeros_(self.expand.bias)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        x0 = self.reduce(volume)
        x1 = self.enc1(x0)
        x2 = self.enc2(F.max_pool2d(x1, 2))
        x3 = self.bottom(F.max_pool2d(x2, 2))
        u2 = F.interpolate(x3, size=x2.shape[-2:], mode="nearest")
        y2 = self.dec2(torch.cat([u2, x2], 1))
        u1 = F.interpolate(y2, size=x1.shape[-2:], mode="nearest")
        y1 = self.dec1(torch.cat([u1, x1], 1))
        return torch.log(volume.clamp_min(1e-6)) + self.expand(y1)


class MAIN(nn.Module):
    """SegNet with the MAIN module at the insertion point (any number of auxiliaries)."""

    def __init__(self, backbone: BackboneConfig, cfg: MainConfig, grid: tuple[int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = SegNet(backbone)
        self.grid = grid
        m = grid[0] * grid[1]
        width = cfg.smooth_channels or (64 if backbone.size == "lite" else 128)
        self.smoother = SmoothingNet(m + 1, width) if cfg.smoothing else None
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
        """(B, K, Hs, Ws) x (B, K, Hs, Ws) -> log-probabilities (B, M+1, Hs, Ws) of A's cells
        over B's M cells and no-match (softmax of the negated distance volume)."""
        b, k, h, w = fa.shape
        a = fa.flatten(2).transpose(1, 2)  # (B, Na, K)
        bb = fb.flatten(2).transpose(1, 2)  # (B, M, K)
        dist = torch.cdist(a, bb)  # (B, Na, M) L2 distances
        nomatch = a.norm(dim=2, keepdim=True)  # d(f_A, 0)
        vol = torch.cat([dist, nomatch], dim=2)
        logits = -vol / self.log_temperature.exp()
        return F.log_softmax(logits, dim=2).transpose(1, 2).reshape(b, -1, h, w)

    def correspondence_logits(self, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
        """The (smoothed, unless NoSmoothing) correspondence logits (B, M+1, Hs, Ws)."""
        log_p = self.raw_volume(fa, fb)
        if self.smoother is None:
            return log_p
        vol = log_p.exp()
        if self.cfg.one_hot:
            vol = F.one_hot(vol.argmax(1), vol.shape[1]).permute(0, 3, 1, 2).float()
        return self.smoother(vol)

    def align(self, fa: torch.Tensor, fb: torch.Tensor):
        """Sample f_B into A's grid. Returns (aligned (B, K, Hs, Ws), best-match probability
        (B, Hs, Ws), no-match probability (B, Hs, Ws), corr logits (B, M+1, Hs, Ws))."""
        logits = self.correspondence_logits(fa, fb)
        prob = logits.softmax(1)
        m = self.no_match
        best, index = prob[:, :m].max(1)
        nomatch = prob[:, m]
        b, k, h, w = fb.shape
        flat = fb.flatten(2)  # (B, K, M)
        gathered = torch.gather(flat, 2, index.flatten(1).unsqueeze(1).expand(b, k, h * w))
        return gathered.view(b, k, h, w), best, nomatch, logits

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
        return self.net.decode(f, skips)

    # ---- the whole thing, for training and evaluation ----------------------------------
    def forward(self, primary: torch.Tensor, aux: torch.Tensor | None = None) -> dict:
        """primary uint8 (B, 3, H, W); aux uint8 (B, 3, H, W) or (B, V, 3, H, W) or None.

        Returns logits (B, classes, H, W), corr_logits (B, V, M+1, Hs, Ws) and source
        (B, Hs, Ws). With no auxiliary the output equals the local model's.
        """
        check_inputs(self, primary, aux)
        fa, skips = self.encode(primary)
        if aux is None or aux.numel() == 0:
            return {"logits": self.decode(fa, skips), "corr_logits": None,
                    "source": torch.zeros(fa.shape[0], *fa.shape[-2:], dtype=torch.long)}
        if aux.dim() == 4:
            aux = aux[:, None]
        b, v = aux.shape[:2]
        fb, _ = self.encode(aux.flatten(0, 1))  # all auxiliaries in one batch
        fb = fb.view(b, v, *fb.shape[1:])
        fa_rep = fa[:, None].expand(-1, v, -1, -1, -1).flatten(0, 1)
        aligned, best, nomatch, logits = self.align(fa_rep, fb.flatten(0, 1))
        split = [t.view(b, v, *t.shape[1:]) for t in (aligned, best, nomatch, logits)]
        fused, source = self.select(fa, list(split[0].unbind(1)), list(split[1].unbind(1)),
                                    list(split[2].unbind(1)))
        return {"logits": self.decode(fused, skips), "corr_logits": split[3],
                "source": source}
