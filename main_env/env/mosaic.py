"""The environment's picture of one step (``render()``): every drone's camera beside its
fused segmentation, with what a reader needs written around the images, never on them:
the policy, each drone's state, its degraded-region mIoU against its local-only output,
whom it received features from and how many bytes, and the class legend.

``mosaic`` is a pure function of arrays, so the environment, the demo and anyone's own
loop draw the same picture; ``step_mosaic`` assembles it from the world and a ``LastStep``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from main_env.data.schema import colorize
from main_env.data.view import BG, DIM, RED, TEXT, bar, class_legend, put_text

if TYPE_CHECKING:
    from main_env.env.world import World

LINK = (255, 210, 60)


@dataclass
class DroneView:
    """What one drone's panel shows."""

    name: str
    image: np.ndarray  # uint8 (H, W, 3): the camera as the drone sees it (degraded)
    segmentation: np.ndarray | None  # uint8 (H, W, 3) colours, None before the first step
    mask: np.ndarray | None  # bool (H, W): the degraded rectangle, None for a clean camera
    region_miou: float | None = None  # fused, in the degraded rectangle (fraction)
    region_miou_local: float | None = None  # the local-only output's
    senders: tuple[str, ...] = ()  # whose features arrived this step
    bytes_received: int = 0  # features (and keys) received this step


def _outline(img: np.ndarray, mask: np.ndarray, scale: int) -> None:
    ys, xs = np.nonzero(mask)
    if len(ys):
        cv2.rectangle(img, (int(xs.min()) * scale, int(ys.min()) * scale),
                      (int(xs.max() + 1) * scale - 1, int(ys.max() + 1) * scale - 1), RED,
                      max(1, scale))


def _header(view: DroneView, width: int) -> np.ndarray:
    h = np.full((54, width, 3), BG, np.uint8)
    degraded = view.mask is not None
    put_text(h, view.name + ("  degraded camera" if degraded else "  clean camera"), (4, 15),
          color=RED if degraded else TEXT)
    if degraded and view.region_miou is not None:
        gain = 100 * (view.region_miou - (view.region_miou_local or 0.0))
        put_text(h, f"mIoU in its rectangle {100 * view.region_miou:.1f} "
                 f"(own camera alone {100 * (view.region_miou_local or 0.0):.1f}, "
                 f"{gain:+.1f})", (4, 32), color=TEXT)
    elif degraded:
        put_text(h, "not stepped yet", (4, 32), color=DIM)
    else:
        put_text(h, "needs no help", (4, 32), color=DIM)
    if view.senders:
        put_text(h, f"received from {', '.join(view.senders)}: "
                 f"{view.bytes_received / 1e3:,.0f} kB", (4, 49), color=LINK)
    else:
        put_text(h, "received no features", (4, 49), color=DIM)
    return h


def mosaic(views: list[DroneView], title: str, scale: int = 2, cols: int | None = None
           ) -> np.ndarray:
    """uint8 (H, W, 3) RGB: a title line, one panel per drone (header, camera,
    segmentation), the class legend."""
    n = len(views)
    cols = cols or (3 if n > 4 else 2)
    rows = -(-n // cols)
    h, w = views[0].image.shape[:2]
    ph, pw = h * scale, w * scale
    gap = 6
    panels = []
    for v in views:
        cam = cv2.resize(v.image, (pw, ph), interpolation=cv2.INTER_NEAREST)
        seg = (cv2.resize(v.segmentation, (pw, ph), interpolation=cv2.INTER_NEAREST)
               if v.segmentation is not None else np.full_like(cam, 60))
        if v.mask is not None:
            for img in (cam, seg):
                _outline(img, v.mask, scale)
        body = np.concatenate([cam, np.full((ph, 2, 3), BG, np.uint8), seg], axis=1)
        panels.append(np.concatenate([_header(v, body.shape[1]), body], axis=0))
    tile_h, tile_w = panels[0].shape[:2]
    width = cols * tile_w + (cols + 1) * gap
    top = bar(width, title, height=28, scale=0.55)
    grid = np.full((rows * tile_h + (rows + 1) * gap, width, 3), BG, np.uint8)
    for d, p in enumerate(panels):
        r, c = divmod(d, cols)
        y, x = gap + r * (tile_h + gap), gap + c * (tile_w + gap)
        grid[y:y + tile_h, x:x + tile_w] = p
    sub = bar(width, "each panel: the drone's camera (left) and its MAIN segmentation "
                     "(right)", height=16, scale=0.4, color=DIM)
    legend = class_legend(width, extra=("red outline: the degraded rectangle", RED))
    return np.concatenate([top, sub, grid, legend], axis=0)


class LastStep(NamedTuple):
    """What the environment's last step did, as ``render()`` draws it."""

    t: int
    t_send: int  # the timestep whose features arrived (each drone's fused job: jobs_for)
    delivered: np.ndarray  # bool (N, N): features delivered to row from column
    region: np.ndarray  # fused degraded-region mIoU per drone (fraction)
    region_local: np.ndarray  # the local-only output's
    received: np.ndarray  # bytes each drone received
    step_bytes: int  # every link's bytes this step


def step_mosaic(world: World, last: LastStep | None, segmentations: list | None,
                caption: str | None = None) -> np.ndarray:
    """The mosaic of the world's current frames after ``last`` (None: before any step),
    ``segmentations`` the label maps of the step's fused jobs; ``caption`` names the policy."""
    w = world
    t = last.t if last else w.last_t
    views = []
    for d in range(w.n):
        delivered = last.delivered[d] if last else np.zeros(w.n, bool)
        views.append(DroneView(
            name=f"drone_{d}", image=w.image(w.frame_key(d, t)),
            segmentation=colorize(segmentations[d]) if last else None,
            mask=w.mask(d, t) if d in w.degraded else None,
            region_miou=float(last.region[d]) if last else None,
            region_miou_local=float(last.region_local[d]) if last else None,
            senders=tuple(f"drone_{b}" for b in np.flatnonzero(delivered)),
            bytes_received=int(last.received[d]) if last else 0))
    title = f"{w.episode.name}  t={t}"
    if caption:
        title += f"   policy: {caption}"
    if last:
        title += f"   all links this step: {last.step_bytes / 1e3:,.0f} kB"
    return mosaic(views, title)
