"""The runtime's message payloads: features, switch codes, geometry and cell replies.

Every message is a ``comm.Header`` frame and its payload frames (``Header.encode``); this
module builds and checks the payloads. Each ``decode_*`` checks every frame and raises
``WireError`` naming what is wrong: a peer's malformed message is dropped and counted,
never fused.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from main_env.env.comm import Codec, WireError


def encode_features(f: torch.Tensor, codec: str) -> list[bytes]:
    """Features (K, Hs, Ws) float32 as the codec sends them: frames of bytes."""
    return Codec(codec).encode(f)


def decode_features(frames: list[bytes], codec: str, shape: tuple) -> torch.Tensor:
    """The receiver's float32 features; equal to ``comm.apply_codec`` of the sent ones.
    A malformed message raises ``WireError``."""
    return Codec(codec).decode(frames, shape)


def decode_message(frames: list[bytes], codec: str, shape: tuple, code_shapes: list
                   ) -> tuple[torch.Tensor, list[np.ndarray]]:
    """A feature reply: the features, then (``code_shapes`` given) one 2-bit frame of
    switch codes per local stage. Every frame is checked; WireError otherwise."""
    from main_env.models import switches

    n = len(Codec(codec).frame_lengths(shape))
    if len(frames) != n + len(code_shapes):
        raise WireError(f"feature reply has {len(frames)} frames, expected "
                        f"{n + len(code_shapes)}")
    for i, (blob, s) in enumerate(zip(frames[n:], code_shapes, strict=True)):
        if len(blob) != -(-int(np.prod(s)) // 4):  # 2 bits per switch
            raise WireError(f"switch frame {i} holds {len(blob)} bytes, expected "
                            f"{-(-int(np.prod(s)) // 4)}")
    codes = [switches.from_wire(blob, s) for blob, s in zip(frames[n:], code_shapes,
                                                           strict=True)]
    return decode_features(frames[:n], codec, shape), codes


def _cell_blocks(code: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """A stage's codes (C, h, w) on a feature grid (Hs, Ws) -> per feature cell its
    r x r stage cells (Hs*Ws, C, r, r), r = h / Hs (``MAIN.gather_codes``'s layout)."""
    c, h, w = code.shape
    hs, ws = grid
    r = h // hs
    return code.reshape(c, hs, r, ws, r).permute(1, 3, 0, 2, 4).reshape(hs * ws, c, r, r)


def needed_reply(payload: bytes, sensor, f: torch.Tensor, codes: list[np.ndarray],
                 stride: int, shape: tuple[int, int], codec: str) -> list[bytes]:
    """A sender's ``send="needed"`` reply to a cell request (``comm.encode_request``): its
    whole depth map warped with the request's pose into the receiver's grid, and for the
    receiver cells the request names that the warp fills, the cell list, their votes and
    the sender cells' features (``comm.CellReply``), then per local stage the switch codes
    those cells sample (2 bits each, ``MAIN.gather_codes``), what the environment's
    ``send="needed"`` fuses. ``sensor``: the sender's own ``SensorRecord``; f (K, Hs, Ws);
    codes: its uint8 switch codes per stage (C, h, w). WireError: a malformed request."""
    from main_env.env.comm import CellReply, decode_request
    from main_env.models import switches
    from main_env.models.main import MAIN
    from main_env.models.registration import matched_index, warp

    k, hs, ws = f.shape
    pose, K, wanted = decode_request(payload, (hs, ws))
    al = warp(sensor, pose, K, shape, stride)
    rc = np.flatnonzero((wanted & (al.score > al.nomatch)).ravel())
    sc = al.index.ravel()[rc]
    area = stride * stride
    votes = np.rint(np.stack([al.score.ravel()[rc], al.nomatch.ravel()[rc]]) * area)
    frames = CellReply(codec, k, hs * ws, area).encode(rc, votes, f.reshape(k, -1)[:, sc])
    index = torch.from_numpy(matched_index(al.index, hs * ws))[None]
    gathered = MAIN.gather_codes([torch.from_numpy(c).long()[None] for c in codes], index)
    return frames + [switches.to_wire(_cell_blocks(g[0], (hs, ws))[rc].numpy())
                     for g in gathered]


class NeededReply(NamedTuple):
    """A ``send="needed"`` reply as the receiver fuses it, in its own grid: ``features``
    (1, K, Hs, Ws), nan where no cell arrived; ``index`` (1, Hs, Ws), each cell its own;
    ``score`` and ``nomatch`` (1, Hs, Ws) from the votes, 0 and 1 where nothing arrived;
    ``codes``, the switch codes per local stage int64 (1, C, h, w)."""

    features: torch.Tensor
    index: torch.Tensor
    score: torch.Tensor
    nomatch: torch.Tensor
    codes: list


def decode_needed(frames: list[bytes], codec: str, shape: tuple, code_shapes: list,
                  area: int) -> NeededReply:
    """A ``send="needed"`` reply's frames decoded (``NeededReply``). ``shape`` = (K, Hs,
    Ws), ``code_shapes`` the stages' (C, h, w). Every frame is checked; WireError
    otherwise."""
    from main_env.env.comm import CellReply
    from main_env.models import switches

    k, hs, ws = shape
    n_st = len(code_shapes)
    if len(frames) < 2 + n_st:
        raise WireError(f"cell reply has {len(frames)} frames, expected at least {2 + n_st}")
    cells, votes, values = CellReply(codec, k, hs * ws, area).decode(
        frames[:len(frames) - n_st])
    m = len(cells)
    feats = torch.full((k, hs * ws), float("nan"))
    feats[:, torch.from_numpy(cells)] = values
    score = np.zeros(hs * ws, np.float32)
    nomatch = np.ones(hs * ws, np.float32)
    score[cells] = votes[0] / area
    nomatch[cells] = votes[1] / area
    codes = []
    for i, (blob, (c, h, w)) in enumerate(zip(frames[len(frames) - n_st:], code_shapes,
                                              strict=True)):
        r = h // hs
        want = -(-m * c * r * r // 4)
        if len(blob) != want:
            raise WireError(f"switch frame {i} holds {len(blob)} bytes, expected {want}")
        blocks = np.zeros((hs * ws, c, r, r), np.uint8)
        blocks[cells] = switches.from_wire(blob, (m, c, r, r))
        grid = torch.from_numpy(blocks).reshape(hs, ws, c, r, r).permute(2, 0, 3, 1, 4)
        codes.append(grid.reshape(1, c, h, w).long())
    index = torch.arange(hs * ws).view(1, hs, ws)
    return NeededReply(feats.view(1, k, hs, ws), index,
                       torch.from_numpy(score).view(1, hs, ws),
                       torch.from_numpy(nomatch).view(1, hs, ws), codes)
