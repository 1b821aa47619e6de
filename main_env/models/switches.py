"""SegNet's pooling switches, in one place: the max-pooling indices each 2x2 window keeps
for its decoder, as window offsets (codes 0..3: 0 top-left, 1 top-right, 2 bottom-left,
3 bottom-right), their uint8 form the perception cache keeps, the 2-bit form the swarm
runtime sends, and the two replacements MAIN makes on peer-fed cells (the peer's own
switches, or a fixed position).
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F


def window_base(h: int, w: int, width: int, device=None) -> torch.Tensor:
    """int64 (h, w): flat index, in an input ``width`` wide, of each 2x2 window's
    top-left pixel."""
    ys = torch.arange(h, device=device).view(h, 1) * 2
    xs = torch.arange(w, device=device).view(1, w) * 2
    return ys * width + xs


def from_codes(codes: torch.Tensor, width: int) -> torch.Tensor:
    """Window offsets (..., h, w) -> the max-pooling indices into an input ``width`` wide."""
    h, w = codes.shape[-2:]
    lut = torch.tensor([0, 1, width, width + 1], device=codes.device)
    return window_base(h, w, width, codes.device) + lut[codes.long()]


def switch_codes(idx: torch.Tensor, size) -> torch.Tensor:
    """2x2 max-pool indices (..., h, w) into an input of ``size`` -> the window offset of
    each maximum, int64 0..3 (0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right)."""
    h, w = idx.shape[-2:]
    width = size[-1]
    off = idx - window_base(h, w, width, idx.device)
    return (off >= width).long() * 2 + off % width


def pack(idx: torch.Tensor) -> np.ndarray:
    """A stage's indices (C, h, w) over a (2h, 2w) input -> uint8 codes (8x smaller than
    the int64 indices: what a drone keeps for its own decoder)."""
    return switch_codes(idx, (2 * idx.shape[-2], 2 * idx.shape[-1])).to(torch.uint8).numpy()


def unpack(codes: np.ndarray) -> torch.Tensor:
    """``pack``'s uint8 codes (C, h, w) -> int64 indices over the (2h, 2w) input."""
    return from_codes(torch.from_numpy(np.ascontiguousarray(codes)), 2 * codes.shape[-1])


def to_wire(codes: np.ndarray) -> bytes:
    """uint8 codes 0..3 -> 2 bits each (the environment counts 2 bits per switch)."""
    flat = codes.reshape(-1).astype(np.uint8)
    pad = (-flat.size) % 4
    flat = np.concatenate([flat, np.zeros(pad, np.uint8)]) if pad else flat
    q = flat.reshape(-1, 4)
    return (q[:, 0] | (q[:, 1] << 2) | (q[:, 2] << 4) | (q[:, 3] << 6)).astype(np.uint8).tobytes()


def from_wire(blob: bytes, shape: tuple) -> np.ndarray:
    """``to_wire``'s bytes -> uint8 codes of ``shape``."""
    b = np.frombuffer(blob, np.uint8)
    q = np.stack([(b >> s) & 3 for s in (0, 2, 4, 6)], 1).reshape(-1)
    return q[:int(np.prod(shape))].reshape(shape)


def peer_switches(skips: list, source: torch.Tensor, codes: list[torch.Tensor]) -> list:
    """``skips`` with the switches of peer-fed cells (``source`` > 0: aux source - 1)
    taken from that peer's sampled ``codes`` (per stage (B, V, C, h, w))."""
    out = []
    for (idx, size), peer in zip(skips, codes, strict=True):
        h, w = idx.shape[-2:]
        src = F.interpolate(source[:, None].float(), size=(h, w), mode="nearest").long()
        j = (src - 1).clamp_min(0)[:, None].expand(-1, 1, peer.shape[2], -1, -1)
        chosen = torch.gather(peer, 1, j).squeeze(1)
        out.append((torch.where(src > 0, from_codes(chosen, size[-1]), idx), size))
    return out


def reset_switches(skips: list, cells: torch.Tensor) -> list:
    """``skips`` (the local encoder's (indices, input size) per pooling stage) with the
    indices of ``cells`` (B, Hs, Ws) bool, on the feature grid, set to the top-left of
    each pooling window, so unpooling there places values at a fixed position."""
    out = []
    for idx, size in skips:
        h, w = idx.shape[-2:]
        here = F.interpolate(cells[:, None].float(), size=(h, w), mode="nearest") > 0.5
        fixed = window_base(h, w, size[-1], idx.device).expand_as(idx)
        out.append((torch.where(here, fixed, idx), size))
    return out
