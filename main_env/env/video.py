"""Writing rendered episodes: .mp4 through OpenCV, .gif through Pillow (matplotlib's)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from main_env.files import make_shareable


def write_video(path: str | os.PathLike, frames: list[np.ndarray], fps: float = 2.0) -> Path:
    """frames: uint8 (H, W, 3) RGB, all the same size. Written atomically."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        if path.suffix.lower() == ".gif":
            from PIL import Image

            imgs = [Image.fromarray(f) for f in frames]
            imgs[0].save(tmp, save_all=True, append_images=imgs[1:],
                         duration=int(1000 / fps), loop=0)
        else:
            h, w = frames[0].shape[:2]
            writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
            if not writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write {path.suffix} video here")
            for f in frames:
                writer.write(np.ascontiguousarray(f[..., ::-1]))
            writer.release()
        make_shareable(tmp)  # mkstemp makes 0600; a picture is shareable
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
