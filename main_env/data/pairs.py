"""Training samples as torch datasets: the paper's Sequence and Cross splits, and
multi-view samples (a primary plus all its peers) for the multi-robot case.

Every sample has a degraded primary image, its auxiliary image(s), the primary's labels,
the degradation mask and the ground-truth correspondence from primary cells into each
auxiliary view's cells. The degradation of sample ``i`` depends only on (seed, i), so a
sample is the same whatever order, worker or epoch it is read in.

Sample keys (tensors): ``primary`` uint8 (3, H, W) degraded; ``primary_clean`` uint8
(3, H, W); ``aux`` uint8 (3, H, W) for pairs, (V, 3, H, W) for multi-view; ``label`` int64
(H, W); ``aux_label`` int64 like ``aux`` without channels; ``mask`` bool (H, W);
``corr`` int64 (Hs, Ws) (pairs) or (V, Hs, Ws) into the auxiliary cell grid with NO_MATCH =
Hs*Ws; ``index`` int64 (4,) = (episode, t_primary, drone_primary, aux) where aux is the
auxiliary timestep (Sequence), the auxiliary drone (Cross) or -1 (multi-view, whose peers
are in ``peers`` int64 (V,)).
"""

from __future__ import annotations

import os
from collections import OrderedDict

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset
from tqdm.auto import tqdm

from main_env.config import derive_rng
from main_env.data.airsim_map import AirSimMap
from main_env.data.correspond import (
    cell_correspondence,
    episode_motion,
    pixel_correspondence,
    view_overlap,
)
from main_env.data.degrade import DegradationConfig, degrade
from main_env.data.schema import Frame
from main_env.data.store import Dataset, Episode
from main_env.errors import ConfigError


class _Samples(TorchDataset):
    """Shared machinery: episode selection, timestep cache, frame and target building."""

    def __init__(self, data: Dataset | AirSimMap | str | os.PathLike, split: str = "train",
                 degradation: DegradationConfig | None = None, seed: int = 0,
                 stride: int = 4, aux_rotation: float = 0.0) -> None:
        # A recorded Dataset, an AirSimMap, or a path to a recorded dataset.
        self.data = Dataset(data) if isinstance(data, (str, os.PathLike)) else data
        self.split = split
        self.episodes: list[Episode] = self.data.split(split)
        self.degradation = degradation or DegradationConfig()
        self.seed = int(seed)
        if stride < 1 or self.data.height % stride or self.data.width % stride:
            raise ConfigError(f"stride {stride} must divide the image size "
                              f"{self.data.height}x{self.data.width}")
        self.stride = stride
        if not 0.0 <= aux_rotation <= 180.0:
            raise ConfigError(f"aux_rotation must be in [0, 180] degrees, got {aux_rotation}")
        # Pairs only: the auxiliary view turned about its centre by an angle drawn per
        # sample in [-aux_rotation, aux_rotation] degrees, its correspondences turned
        # with it (``rotate_view``), so matching sees the headings other drones fly at.
        self.aux_rotation = float(aux_rotation)
        self._cache: OrderedDict[tuple[int, int], dict] = OrderedDict()
        self.items: list[tuple[int, ...]] = []

    def __len__(self) -> int:
        return len(self.items)

    def _timestep(self, e: int, t: int) -> dict:
        key = (e, t)
        if key not in self._cache:
            self._cache[key] = self.episodes[e].timestep(t)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return self._cache[key]

    _cache_size = 8

    def preload(self, max_bytes: float = 8e9, progress: bool = False) -> bool:
        """Keep every timestep of these episodes in memory (decompressed once), if they
        fit in ``max_bytes``; True if they were loaded. Samples are unchanged: a training
        run that draws frames at random reads each shard member once instead of once per
        draw (most of a sample's time without this)."""
        n = sum(ep.num_steps for ep in self.episodes)
        drones = max((ep.num_drones for ep in self.episodes), default=0)
        # rgb 3 + depth 4 + semantic 1 + instance 4 bytes per pixel and drone
        need = n * drones * self.data.height * self.data.width * 12
        if need > max_bytes:
            return False
        self._cache_size = max(self._cache_size, n)
        for e, ep in enumerate(tqdm(self.episodes, desc=f"load {self.split} episodes",
                                    unit="episode", disable=not progress)):
            for t in range(ep.num_steps):
                self._timestep(e, t)
        return True

    def frame(self, e: int, t: int, d: int) -> Frame:
        """Drone ``d``'s recorded frame at ``t`` of episode ``e`` (of ``episodes``)."""
        return self._frame(e, t, d)

    def views(self, i: int) -> tuple[int, tuple[int, int], tuple[int, int]]:
        """Sample i's episode (index into ``episodes``) and its primary and auxiliary
        views (t, drone)."""
        raise NotImplementedError(f"{type(self).__name__} has no single auxiliary view")

    def _frame(self, e: int, t: int, d: int) -> Frame:
        ep = self.episodes[e]
        arr = self._timestep(e, t)
        return Frame(arr["rgb"][d], arr["depth"][d], arr["semantic"][d], arr["instance"][d],
                     ep.poses[t, d], ep.intrinsics[d], float(ep.times[t]))

    def _pixel_corr(self, e: int, a: tuple[int, int], b: tuple[int, int]) -> np.ndarray:
        """Pixel correspondences from view a = (t, drone) into view b of episode e."""
        fa, fb = self._frame(e, *a), self._frame(e, *b)
        return pixel_correspondence(fa, fb, episode_motion(self.episodes[e], a[0], b[0]))

    def _corr(self, e: int, a: tuple[int, int], b: tuple[int, int]) -> np.ndarray:
        return cell_correspondence(self._pixel_corr(e, a, b), self._frame(e, *b).depth.shape,
                                   self.stride)

    def _primary(self, i: int, e: int, t: int, d: int) -> dict:
        frame = self._frame(e, t, d)
        rng = derive_rng(self.seed, i)
        degraded, mask = degrade(frame.rgb, rng, self.degradation)
        return {
            "primary": _chw(degraded),
            "primary_clean": _chw(frame.rgb),
            "label": torch.from_numpy(frame.semantic.astype(np.int64)),
            "mask": torch.from_numpy(mask),
        }

    def _pair(self, i: int, e: int, primary: tuple[int, int], aux_view: tuple[int, int],
              aux_id: int) -> dict:
        """Sample i: primary view (t, drone) degraded, one auxiliary view, targets."""
        out = self._primary(i, e, *primary)
        aux = self._frame(e, *aux_view)
        pix = self._pixel_corr(e, primary, aux_view)
        rgb, semantic = aux.rgb, aux.semantic
        if self.aux_rotation > 0:
            angle = derive_rng(self.seed, 7, i).uniform(-self.aux_rotation, self.aux_rotation)
            rgb, semantic, pix = rotate_view(rgb, semantic, pix, angle)
        out["aux"] = _chw(rgb)
        out["aux_label"] = torch.from_numpy(semantic.astype(np.int64))
        out["corr"] = torch.from_numpy(cell_correspondence(pix, aux.depth.shape, self.stride))
        out["index"] = torch.tensor([e, primary[0], primary[1], aux_id])
        return out

    def _check_index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} is outside 0..{len(self) - 1}")
        return i % len(self)


def rotate_view(rgb: np.ndarray, semantic: np.ndarray, pixel_corr: np.ndarray,
                angle: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An auxiliary view turned by ``angle`` degrees (counter-clockwise) about its centre:
    the image (bilinear; black outside), its labels (nearest; unlabeled outside) and the
    pixel correspondences into it (``pixel_correspondence``'s layout: the pixel nearest
    each matched pixel's turned position, NO_MATCH where that leaves the image)."""
    import cv2

    h, w = semantic.shape
    m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), float(angle), 1.0)
    rgb = cv2.warpAffine(rgb, m, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    semantic = cv2.warpAffine(semantic, m, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
    nm = h * w
    flat = pixel_corr.ravel()
    ok = flat != nm
    v, u = np.divmod(np.where(ok, flat, 0), w)
    # OpenCV's pixel (u, v) is the point (u, v): the turned point's nearest pixel
    x = np.rint(m[0, 0] * u + m[0, 1] * v + m[0, 2]).astype(np.int64)
    y = np.rint(m[1, 0] * u + m[1, 1] * v + m[1, 2]).astype(np.int64)
    ok &= (x >= 0) & (x < w) & (y >= 0) & (y < h)
    target = np.clip(y, 0, h - 1) * w + np.clip(x, 0, w - 1)
    return rgb, semantic, np.where(ok, target, nm).reshape(pixel_corr.shape)


def _chw(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))


class SequencePairs(_Samples):
    """The Sequence split: the same drone at t (primary, degraded) and t - k (auxiliary)."""

    def __init__(self, data, split: str = "train", k: int = 1, **kwargs) -> None:
        super().__init__(data, split, **kwargs)
        if k < 1:
            raise ConfigError(f"sequence offset k must be at least 1, got {k}")
        self.k = k
        for e, ep in enumerate(self.episodes):
            for d in range(ep.num_drones):
                for t in range(k, ep.num_steps):
                    self.items.append((e, t, d))

    def __getitem__(self, i: int) -> dict:
        i = self._check_index(i)
        e, t, d = self.items[i]
        return self._pair(i, e, (t, d), (t - self.k, d), t - self.k)

    def views(self, i: int) -> tuple[int, tuple[int, int], tuple[int, int]]:
        e, t, d = self.items[self._check_index(i)]
        return e, (t, d), (t - self.k, d)


class CrossPairs(_Samples):
    """The Cross split: two different drones at the same t, every ordered pair, or with
    ``min_overlap`` > 0 only the pairs in which the auxiliary drone sees at least that
    fraction of the primary's view (estimated on every 4th pixel; for training: most
    random pairs of a non-rigid swarm barely overlap, so the correspondence loss sees
    few true matches)."""

    def __init__(self, data, split: str = "train", min_overlap: float = 0.0,
                 progress: bool = False, **kwargs) -> None:
        super().__init__(data, split, **kwargs)
        if not 0.0 <= min_overlap <= 1.0:
            raise ConfigError(f"min_overlap must be a fraction in [0, 1], got {min_overlap}")
        self.min_overlap = float(min_overlap)
        steps = [(e, t) for e, ep in enumerate(self.episodes) for t in range(ep.num_steps)]
        for e, t in tqdm(steps, desc="cross pairs: overlap", unit="step",
                         disable=not (progress and min_overlap > 0)):
            n = self.episodes[e].num_drones
            frames = [self._frame(e, t, d) for d in range(n)] if min_overlap > 0 else None
            for a in range(n):
                for b in range(n):
                    if a != b and (frames is None or view_overlap(
                            frames[a], frames[b], episode_motion(self.episodes[e], t, t))
                            >= min_overlap):
                        self.items.append((e, t, a, b))
        if not self.items:
            raise ConfigError(f"no Cross pair of the {split!r} episodes overlaps by "
                              f"{min_overlap}; lower min_overlap")

    def __getitem__(self, i: int) -> dict:
        i = self._check_index(i)
        e, t, a, b = self.items[i]
        return self._pair(i, e, (t, a), (t, b), b)

    def views(self, i: int) -> tuple[int, tuple[int, int], tuple[int, int]]:
        e, t, a, b = self.items[self._check_index(i)]
        return e, (t, a), (t, b)


class MultiViewSamples(_Samples):
    """A degraded primary drone plus its peers at the same t (peers in drone order): all
    N-1 of them, or ``views`` of them drawn per sample (the same for sample i whatever
    order it is read in), as a drone that asks some of its peers receives them."""

    def __init__(self, data, split: str = "train", views: int | None = None,
                 **kwargs) -> None:
        super().__init__(data, split, **kwargs)
        n = min((ep.num_drones for ep in self.episodes), default=0)
        if views is not None and not 1 <= views <= n - 1:
            raise ConfigError(f"views must be between 1 and {n - 1} (the peers of a drone), "
                              f"got {views}")
        self.views = views
        for e, ep in enumerate(self.episodes):
            for t in range(ep.num_steps):
                for a in range(ep.num_drones):
                    self.items.append((e, t, a))

    def __getitem__(self, i: int) -> dict:
        i = self._check_index(i)
        e, t, a = self.items[i]
        out = self._primary(i, e, t, a)
        peers = [b for b in range(self.episodes[e].num_drones) if b != a]
        if self.views is not None:
            pick = derive_rng(self.seed, 5, i).choice(len(peers), self.views, replace=False)
            peers = [peers[j] for j in sorted(pick)]
        frames = [self._frame(e, t, b) for b in peers]
        out["aux"] = torch.stack([_chw(f.rgb) for f in frames])
        out["aux_label"] = torch.from_numpy(np.stack([f.semantic for f in frames]).astype(np.int64))
        out["corr"] = torch.from_numpy(np.stack([self._corr(e, (t, a), (t, b)) for b in peers]))
        out["index"] = torch.tensor([e, t, a, -1])
        out["peers"] = torch.tensor(peers)
        return out
