"""Camera degradations, seeded and reproducible.

The paper's degradation is a rectangle of uniformly distributed noise over the primary
image (dirt or rain on the lens). Blur, black-out, fog and a semi-transparent smudge are
offered beside it, and a config may name several kinds to draw among. Each
kind acts inside a rectangle and returns the degraded image and a boolean mask of the
degraded region, inside which the paper's metrics are computed. Sampling the rectangle
(``sample_rect``) is separate from applying it (``apply``), so an environment can keep
the same rectangle over an episode, like dirt that stays on a lens.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from main_env.errors import ConfigError

KINDS = ("noise", "blur", "blackout", "fog", "smudge")
#: A smudge's opacity (the share of the dirt's colour at the smear's densest), drawn
#: uniformly per frame key from this range: a semi-transparent film the scene shows
#: through, the subtlest kind.
SMUDGE_OPACITY = (0.3, 0.6)
SMUDGE_COLOUR = (118.0, 104.0, 84.0)  # RGB of the film: brownish grey road dirt


@dataclass(frozen=True)
class DegradationConfig:
    """kind: one of KINDS, or a tuple of them (each rectangle's kind is then drawn among
    them); size: (min, max) side of the rectangle as a fraction of the image side,
    sampled independently for height and width; blur_sigma in pixels; fog_density in
    [0, 1] (the share of the fog colour)."""

    kind: str | tuple[str, ...] = "noise"
    size: tuple[float, float] = (0.3, 0.6)
    blur_sigma: float = 6.0
    fog_density: float = 0.8

    def __post_init__(self) -> None:
        kinds = (self.kind,) if isinstance(self.kind, str) else self.kind
        if not isinstance(kinds, (tuple, list)) or not kinds or any(
                k not in KINDS for k in kinds) or len(set(kinds)) != len(kinds):
            raise ConfigError(f"unknown degradation kind {self.kind!r}; expected one of "
                              f"{KINDS}, or a tuple of distinct ones (drawn among)")
        if not isinstance(self.kind, str):
            object.__setattr__(self, "kind", tuple(self.kind))
        lo, hi = self.size
        if not 0.0 < lo <= hi <= 1.0:
            raise ConfigError(f"degradation size must satisfy 0 < min <= max <= 1, got "
                              f"{self.size}")
        if not 0.0 <= self.fog_density <= 1.0:
            raise ConfigError(f"fog_density must be in [0, 1], got {self.fog_density}")

    @property
    def kinds(self) -> tuple[str, ...]:
        """The kinds a rectangle can have (one, or those drawn among)."""
        return (self.kind,) if isinstance(self.kind, str) else self.kind

    def of_kind(self, kind: str) -> DegradationConfig:
        """This config with the one kind ``kind`` (a drawn rectangle's)."""
        return replace(self, kind=kind)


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
    elif cfg.kind == "smudge":
        out[region] = _smudge(image[region], rng)
    else:
        raise ConfigError(f"apply needs one degradation kind, got {cfg.kind!r} (draw one "
                          f"with degrade(), or use cfg.of_kind)")
    return out, mask


def _smudge(patch: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A semi-transparent film over ``patch`` uint8 (h, w, 3): the scene slightly
    softened, under the dirt's colour at an opacity drawn from ``SMUDGE_OPACITY`` that
    varies smoothly across the smear (a blurred random field, between 70 % and 100 % of
    the drawn opacity)."""
    h, w = patch.shape[:2]
    opacity = rng.uniform(*SMUDGE_OPACITY)
    field = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0),
                             sigmaX=max(2.0, max(h, w) / 8), borderType=cv2.BORDER_REFLECT)
    field = (field - field.min()) / max(float(np.ptp(field)), 1e-6)
    alpha = (opacity * (0.7 + 0.3 * field))[..., None]
    soft = cv2.GaussianBlur(patch, (0, 0), sigmaX=1.5, borderType=cv2.BORDER_REFLECT)
    mixed = (1 - alpha) * soft.astype(np.float32) + alpha * np.float32(SMUDGE_COLOUR)
    return np.clip(mixed + 0.5, 0, 255).astype(np.uint8)


def degrade(image: np.ndarray, rng: np.random.Generator,
            cfg: DegradationConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sample a rectangle and apply the degradation: (degraded image, mask)."""
    cfg = cfg or DegradationConfig()
    if len(cfg.kinds) > 1:  # a kind drawn among the config's
        cfg = cfg.of_kind(cfg.kinds[int(rng.integers(len(cfg.kinds)))])
    rect = sample_rect(rng, image.shape[0], image.shape[1], cfg)
    return apply(image, rect, cfg, rng)
