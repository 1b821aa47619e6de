"""A learned need map: which of a drone's feature cells its own camera cannot be trusted
on, from its image alone.

The noise detector of ``data/sensors.py`` (``dirt_estimate``) sees colour noise and
nothing else. ``NeedMapNet`` is a small convolutional head (about 85k weights) that
reads the drone's own image and gives a logit per feature cell; it is trained against
the world's true degradations of every kind (``learn/needmap.py``: privileged at training
time only). A cell is *needed* when the degradation changes its pixels by more than
``NEEDED_THRESHOLD`` grey levels on average (``needed_cells``): a blurred flat wall is not
needed, a smudged street is. ``NeedMap`` is the on-board estimator the environment
uses with ``need_map="learned"``: what a ``send="needed"`` request asks for, what the
pose refinement leaves out, what a sender does not vouch for, and what policies read.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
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

#: A cell is needed where the degradation changes its pixels by more than this many grey
#: levels (of 255), averaged over the cell's pixels and colour channels.
NEEDED_THRESHOLD = 8.0
#: The shipped need map (trained by ``main-env model need-map``).
WEIGHTS = Path(__file__).parent / "weights" / "needmap-lite"


def needed_cells(clean: np.ndarray, degraded: np.ndarray, stride: int) -> np.ndarray:
    """bool (H/stride, W/stride): the cells whose pixels the degradation changed by more
    than ``NEEDED_THRESHOLD`` on average (uint8 (H, W, 3) images before and after)."""
    diff = np.abs(degraded.astype(np.float32) - clean.astype(np.float32)).mean(-1)
    h, w = diff.shape
    cells = diff.reshape(h // stride, stride, w // stride, stride).mean((1, 3))
    return cells > NEEDED_THRESHOLD


class _Res(nn.Module):
    def __init__(self, width: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.conv(x))


class NeedMapNet(nn.Module):
    """Image uint8-range float (B, 3, H, W) -> need logits (B, H/stride, W/stride), for
    ``stride`` 4 (two stride-2 convolutions) and a context of dilated residual blocks."""

    def __init__(self, width: int = 48, stride: int = 4) -> None:
        super().__init__()
        if stride != 4:
            raise ConfigError(f"NeedMapNet predicts cells of stride 4, got {stride}")
        self.width, self.stride = width, stride
        self.stem = nn.Sequential(
            nn.Conv2d(3, 24, 3, padding=1), nn.ReLU(),
            nn.Conv2d(24, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, width, 3, stride=2, padding=1), nn.ReLU())
        self.context = nn.Sequential(*[_Res(width, d) for d in (1, 2, 4, 8)])
        self.head = nn.Conv2d(width, 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image / 127.5 - 1.0
        return self.head(self.context(self.stem(x)))[:, 0]


class NeedMap:
    """The on-board estimator: ``need(rgb, stride)`` -> bool (H/stride, W/stride), the
    cells the net's probability puts over ``threshold``; results cached per image."""

    def __init__(self, net: NeedMapNet, image_size: tuple[int, int], threshold: float = 0.5,
                 digest: str = "", cache: int = 4096) -> None:
        self.net = net.eval()
        self.image_size = tuple(int(v) for v in image_size)
        self.threshold = float(threshold)
        self.digest = digest
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._size = cache

    def probabilities(self, images: np.ndarray) -> np.ndarray:
        """float32 (B, H/4, W/4) need probabilities of uint8 images (B, H, W, 3)."""
        images = np.asarray(images)
        if images.shape[1:3] != self.image_size:
            raise ConfigError(f"the need map was trained on {self.image_size[0]}x"
                              f"{self.image_size[1]} images, got {images.shape[1]}x"
                              f"{images.shape[2]}; train one for this image size "
                              f"(`main-env model need-map`)")
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
            return torch.sigmoid(self.net(x)).numpy()

    def __call__(self, rgb: np.ndarray, stride: int) -> np.ndarray:
        if stride != self.net.stride:
            raise ConfigError(f"the need map gives cells of stride {self.net.stride}, asked "
                              f"for stride {stride} (another MAIN grid)")
        key = hashlib.blake2b(np.ascontiguousarray(rgb).data, digest_size=16).digest()
        hit = self._cache.get(key)
        if hit is None:
            hit = self.probabilities(rgb[None])[0] > self.threshold
            self._cache[key] = hit
            if len(self._cache) > self._size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return hit.copy()


#: The need map's checkpoint format (``files.save_checkpoint_files``).
FORMAT = "main-env-need-map"


def save_need_map(net: NeedMapNet, path: str | os.PathLike, meta: dict) -> None:
    """``path``.safetensors (float16) and its record ``path``.json (width, stride,
    ``meta``: the image size it was trained on, its threshold and what it measured)."""
    save_checkpoint_files(path, net, FORMAT, {"width": net.width, "stride": net.stride,
                                              **meta}, half=True)


def load_need_map(path: str | os.PathLike | None = None) -> NeedMap:
    """The need map at ``path`` (default: the shipped one); ``CheckpointError`` names a
    missing, torn or mismatched checkpoint."""
    path = WEIGHTS if path is None else path
    meta = read_checkpoint_record(path, FORMAT, "need map",
                                  "train one with `main-env model need-map`")
    net = load_checkpoint_weights(path, NeedMapNet(int(meta["width"]), int(meta["stride"])),
                                  meta, "need map")
    return NeedMap(net, tuple(meta["image_size"]), float(meta["threshold"]),
                   meta["weights_sha256"][:16])
