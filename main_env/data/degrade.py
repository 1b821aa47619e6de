"""Camera degradations, seeded and reproducible.

The paper's degradation is a rectangle of uniformly distributed noise over the primary
image (dirt or rain on the lens). Blur, black-out and fog are offered beside it. Each
kind acts inside a rectangle and returns the degraded image and a boolean mask of the
degraded region, inside which the paper's metrics are computed. Sampling the rectangle
(``sample_rect``) is separate from applying it (``apply``), so an environment can keep
the same rectangle over an episode, like dirt that stays on a lens.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from main_env.errors import ConfigError

KINDS = ("noise", "blur", "blackout", "fog")


@dataclass(frozen=True)
class DegradationConfig:
    """kind: one of KINDS; size: (min, max) side of the rectangle as a fraction of the
    image side, sampled independently for height and width; blur_sigma in pixels;
    fog_density in [0, 1] (the share of the fog colour)."""

    kind: str = "noise"
    size: tuple[float, float] = (0.3, 0.6)
    blur_sigma: float = 6.0
    fog_density: float = 0.8

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"unknown degradation kind {self.kind!r}; expected one of {KINDS}")
        lo, hi = self.size
        if not 0.0 < lo <= hi <= 1.0:
            raise ConfigError(f"degradation size must satisfy 0 < min <= max <= 1, got "
                              f"{self.size}")
        if not 0.0 <= self.fog_density <= 1.0:
            raise ConfigError(f"fog_density must be in [0, 1], got {self.fog_density}")


@dataclass(frozen=True)
class Rect:
    """A pixel rectangle: rows y0..y1-1, columns x0..x1-1."""

    y0: int
    x0: int
    y1: int
    x1: int

    def mask(self, height: int, width: int) -> np.ndarray:
        m = np.zeros((height, width), dtype=bool)
        m[self.y0:self.y1, self.x0:self.x1] = True
        return m

    def shifted(self, dy: int, dx: int, height: int, width: int) -> Rect:
        """The rectangle moved by (dy, dx), clamped to stay inside the image."""
        dy = int(np.clip(dy, -self.y0, height - self.y1))
        dx = int(np.clip(dx, -self.x0, width - self.x1))
        return Rect(self.y0 + dy, self.x0 + dx, self.y1 + dy, self.x1 + dx)


def sample_rect(rng: np.random.Generator, height: int, width: int,
                cfg: DegradationConfig) -> Rect:
    """A random rectangle whose sides are ``cfg.size`` fractions of the image sides."""
    lo, hi = cfg.size
    rh = max(1, int(round(rng.uniform(lo, hi) * height)))
    rw = max(1, int(round(rng.uniform(lo, hi) * width)))
    y0 = int(rng.integers(0, height - rh + 1))
    x0 = int(rng.integers(0, width - rw + 1))
    return Rect(y0, x0, y0 + rh, x0 + rw)


def apply(image: np.ndarray, rect: Rect, cfg: DegradationConfig,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """image: uint8 (H, W, 3) -> (degraded uint8 (H, W, 3), mask bool (H, W)).

    The input is not modified.
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be uint8 (H, W, 3), got {image.dtype}{image.shape}")
    h, w = image.shape[:2]
    out = image.copy()
    mask = rect.mask(h, w)
    region = (slice(rect.y0, rect.y1), slice(rect.x0, rect.x1))
    if cfg.kind == "noise":
        out[region] = rng.integers(0, 256, size=out[region].shape, dtype=np.uint8)
    elif cfg.kind == "blackout":
        out[region] = 0
    elif cfg.kind == "blur":
        blurred = cv2.GaussianBlur(image, (0, 0), sigmaX=cfg.blur_sigma,
                                   borderType=cv2.BORDER_REFLECT)
        out[region] = blurred[region]
    elif cfg.kind == "fog":
        fog = np.array([200.0, 203.0, 208.0])
        patch = image[region].astype(np.float64)
        out[region] = np.clip((1 - cfg.fog_density) * patch + cfg.fog_density * fog, 0,
                              255).astype(np.uint8)
    return out, mask


def degrade(image: np.ndarray, rng: np.random.Generator,
            cfg: DegradationConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sample a rectangle and apply the degradation: (degraded image, mask)."""
    cfg = cfg or DegradationConfig()
    rect = sample_rect(rng, image.shape[0], image.shape[1], cfg)
    return apply(image, rect, cfg, rng)
