"""The communication model: codecs, byte accounting, budgets and link faults.

Bytes are counted here and nowhere else. A feature message of C x H x W values costs
``C*H*W*bits/8`` bytes plus a fixed header (and, for int8, a scale and offset per
channel); a key costs ``key_dim*bits/8`` plus the header. Codecs are applied to what is
sent, so a lossy codec changes what the receiver fuses.

Budget rule (documented order): every agent receives every peer's key first (the
handshake: N-1 key messages, charged against its ``bandwidth_budget`` and the swarm's
``swarm_budget`` before any feature); then each agent's granted requests are its
requested peers in ascending peer order, each granted while its bytes fit in what is left
of the agent's budget for the step and of the swarm-wide budgets (``swarm_budget`` bytes,
``swarm_replies`` messages); agents are served in ascending agent order, or with
``grant_order="random"`` in an order drawn afresh each step from the link's stream (so no
drone is always first). A refused request costs nothing.

What a granted message meets is the link model's (``env/linkmodel.py``, a plug-in): it
is lost with probability ``drop_prob``, or with ``gilbert_elliott`` by a two-state
(good, bad) Markov chain per ordered pair of drones (it starts in its stationary state
at the episode's first step, moves every step whether or not anyone asks, and loses a
message with its state's probability, so losses come in bursts that last over steps),
or by whatever ``link_model`` says (``"distance"``: log-distance path loss with
shadowing, from the drones' true distance).

Every message, on the wire as in the count, is one ``Header`` (``HEADER_BYTES``) and its
payload: a key is broadcast without being asked for; a feature request is a header alone
(``send="all"``) or a header and the receiver's pose, intrinsics and cell mask
(``send="needed"``), counted as sent by the agent that asks.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
import torch

from main_env.env.linkmodel import LinkModel, link_model_of
from main_env.errors import ConfigError

CODECS = ("fp32", "fp16", "int8")
#: Whom a swarm-wide budget serves first: receivers in ascending index (every step the
#: same drones first), or in an order drawn afresh each step (fair on average).
GRANT_ORDERS = ("index", "random")
HEADER_BYTES = 32  # every message's fixed header (``Header``)
POSE_BYTES = 48  # a pose estimate: rotation (3 x 3) and position (3), fp32
POSE_DIM = 12  # the numbers of one pose estimate on the wire
INTRINSICS_BYTES = 16  # fx, fy, cx, cy (fp32)


@dataclass(frozen=True)
class LinkConfig:
    codec: str = "fp32"
    key_codec: str = "fp16"
    bandwidth_budget: float | None = None  # bytes received per agent per step; None = no cap
    swarm_budget: float | None = None  # bytes received by all agents per step
    drop_prob: float = 0.0
    latency_steps: int = 0
    swarm_replies: int | None = None  # feature messages granted in the swarm per step
    grant_order: str = "index"  # receivers served in index order, or "random" each step
    # a bursty link per ordered pair: (p good->bad, p bad->good, loss good, loss bad)
    gilbert_elliott: tuple[float, float, float, float] | None = None
    # what a granted message meets, as a plug-in (env/linkmodel.py): a LinkModel or a
    # name of LINK_MODELS; None: drop_prob's or gilbert_elliott's
    link_model: Any = None

    def __post_init__(self) -> None:
        for name in ("codec", "key_codec"):
            if getattr(self, name) not in CODECS:
                raise ConfigError(f"{name} must be one of {CODECS}, got {getattr(self, name)!r}")
        if not 0.0 <= self.drop_prob <= 1.0:
            raise ConfigError(f"drop_prob must be in [0, 1], got {self.drop_prob}")
        if not isinstance(self.latency_steps, (int, np.integer)) or self.latency_steps < 0:
            raise ConfigError(f"latency_steps must be a non-negative integer, got "
                              f"{self.latency_steps!r}")
        for name in ("bandwidth_budget", "swarm_budget"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ConfigError(f"{name} must be >= 0 bytes or None, got {v}")
        r = self.swarm_replies
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, np.integer))
                              or r < 0):
            raise ConfigError(f"swarm_replies must be an integer >= 0 (feature messages "
                              f"the swarm may move per step) or None, got {r!r}")
        if self.grant_order not in GRANT_ORDERS:
            raise ConfigError(f"grant_order must be one of {GRANT_ORDERS}, got "
                              f"{self.grant_order!r}")
        ge = self.gilbert_elliott
        if ge is not None:
            if isinstance(ge, (str, bytes)) or not hasattr(ge, "__len__") or len(ge) != 4 \
                    or not all(isinstance(v, (int, float, np.integer, np.floating))
                               and not isinstance(v, bool) and 0.0 <= v <= 1.0 for v in ge):
                raise ConfigError(f"gilbert_elliott must be four probabilities (p good to "
                                  f"bad, p bad to good, loss when good, loss when bad), "
                                  f"got {ge!r}")
            if ge[0] + ge[1] <= 0:
                raise ConfigError(f"gilbert_elliott {tuple(ge)}: a link must be able to "
                                  f"change state (p good to bad + p bad to good > 0)")
            if self.drop_prob > 0:
                raise ConfigError(f"drop_prob {self.drop_prob} and gilbert_elliott are two "
                                  f"loss models; give one of them")
        _ = self.model  # a bad link_model is refused here, before anything is opened

    @cached_property
    def model(self) -> LinkModel:
        """What a granted message meets (``linkmodel.link_model_of``)."""
        return link_model_of(self.link_model, self.drop_prob, self.gilbert_elliott)

    @property
    def lossy(self) -> bool:
        """Whether a granted message can be lost (a random draw each step)."""
        return self.model.lossy


def feature_bytes(channels: int, height: int, width: int, codec: str) -> int:
    """Bytes of one feature-map message (int8: a scale and offset per channel)."""
    return Codec(codec).message_bytes((channels, height, width))


def switch_bytes(stages: list[tuple[int, int, int]]) -> int:
    """Bytes of the pooling switches a MAIN message carries beside the features
    (``switches="peer"``): 2 bits per channel and 2x2 window of each local stage, given as
    (channels, height, width) of the pooled output; sent losslessly whatever the codec."""
    return sum(c * h * w * 2 for c, h, w in stages) // 8


def registration_bytes(depth_shape: tuple[int, int]) -> int:
    """Bytes a registered reply (``alignment="pose"``, ``send="all"``) adds beside the
    features: the sender's pose estimate and intrinsics, and its depth map sub-sampled to
    ``depth_shape`` (fp16; ``models.registration.received_geometry``), from which the
    receiver warps the sender's cells into its own grid with its own pose estimate."""
    return POSE_BYTES + INTRINSICS_BYTES + 2 * depth_shape[0] * depth_shape[1]


def pose_vector(pose: np.ndarray) -> np.ndarray:
    """float32 (12,): a pose (4, 4) as it travels, rotation row-major then position."""
    return np.concatenate([pose[:3, :3].ravel(), pose[:3, 3]]).astype(np.float32)


def pose_matrix(vector: np.ndarray) -> np.ndarray:
    """float64 (4, 4) world-from-camera from a pose vector (12,): ``pose_vector``'s
    inverse."""
    v = np.asarray(vector, np.float64)
    pose = np.eye(4)
    pose[:3, :3] = v[:9].reshape(3, 3)
    pose[:3, 3] = v[9:12]
    return pose


def decode_pose(frame: bytes) -> np.ndarray:
    """float32 (12,) from a broadcast pose frame (``pose_vector``'s, little-endian fp32);
    WireError names a frame of the wrong size or a non-finite value."""
    if len(frame) != POSE_BYTES:
        raise WireError(f"pose frame holds {len(frame)} bytes, expected {POSE_BYTES}")
    v = np.frombuffer(frame, "<f4").astype(np.float32)
    if not np.isfinite(v).all():
        raise WireError("pose frame holds a non-finite value")
    return v


def encode_geometry(pose: np.ndarray, K: np.ndarray, depth: np.ndarray) -> list[bytes]:
    """A registered reply's geometry as frames: the pose (rotation row-major, then
    position; float32), the intrinsics (fx, fy, cx, cy; float32) and the depth map
    (float16, ``models.registration.received_geometry``'s); ``registration_bytes``
    counts them."""
    return [pose_vector(pose).astype("<f4").tobytes(), _intrinsics_frame(K),
            np.asarray(depth, "<f2").tobytes()]


def decode_geometry(frames: list[bytes], depth_shape: tuple[int, int]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose float64 (4, 4), K float64 (3, 3), depth float32 ``depth_shape``) from
    ``encode_geometry``'s frames; WireError names a frame of the wrong size, a
    non-finite pose or intrinsics, or a rotation that is not one."""
    want = [48, 16, 2 * depth_shape[0] * depth_shape[1]]
    if len(frames) != 3:
        raise WireError(f"geometry has {len(frames)} frames, expected 3")
    for name, f, n in zip(("pose", "intrinsics", "depth"), frames, want, strict=True):
        if len(f) != n:
            raise WireError(f"geometry {name} frame holds {len(f)} bytes, expected {n}")
    pose, K = _pose_and_intrinsics(frames[0], frames[1], "geometry")
    depth = np.frombuffer(frames[2], "<f2").astype(np.float32).reshape(depth_shape)
    return pose, K, depth


def _pose_and_intrinsics(pose_frame: bytes, k_frame: bytes, what: str
                         ) -> tuple[np.ndarray, np.ndarray]:
    """A pose (4, 4) and intrinsics (3, 3), float64, from their fp32 frames (48 and 16
    bytes, sizes checked by the caller); WireError on a non-finite value, a non-positive
    focal length or a rotation that is not one."""
    v = np.frombuffer(pose_frame, "<f4").astype(np.float64)
    k = np.frombuffer(k_frame, "<f4").astype(np.float64)
    if not (np.isfinite(v).all() and np.isfinite(k).all() and (k[:2] > 0).all()):
        raise WireError(f"{what} with a non-finite pose or non-positive focal lengths")
    pose = pose_matrix(v)
    if np.abs(pose[:3, :3] @ pose[:3, :3].T - np.eye(3)).max() > 1e-3:
        raise WireError(f"{what} pose's rotation is not orthonormal")
    K = np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])
    return pose, K


def _intrinsics_frame(K: np.ndarray) -> bytes:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], "<f4").tobytes()


def encode_request(pose: np.ndarray, K: np.ndarray, wanted: np.ndarray) -> bytes:
    """A ``send="needed"`` request's payload: the receiver's pose estimate and intrinsics
    (fp32, as ``encode_geometry``) and the bitmask of the cells it wants (``wanted`` bool
    (Hs, Ws), row-major, ``np.packbits``); ``needed_request_bytes`` counts it (with the
    header)."""
    return (pose_vector(pose).astype("<f4").tobytes() + _intrinsics_frame(K)
            + np.packbits(np.asarray(wanted, bool).ravel()).tobytes())


def decode_request(blob: bytes, grid: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose float64 (4, 4), K float64 (3, 3), wanted bool ``grid``) from
    ``encode_request``'s payload; WireError names a payload of the wrong size or a bad
    pose (``decode_geometry``'s checks)."""
    cells = grid[0] * grid[1]
    want = POSE_BYTES + INTRINSICS_BYTES + mask_bytes(cells)
    if len(blob) != want:
        raise WireError(f"cell request holds {len(blob)} bytes, expected {want}")
    pose, K = _pose_and_intrinsics(blob[:POSE_BYTES], blob[POSE_BYTES:POSE_BYTES + 16],
                                   "cell request")
    bits = np.unpackbits(np.frombuffer(blob[POSE_BYTES + 16:], np.uint8))[:cells]
    return pose, K, bits.astype(bool).reshape(grid)


def as_sent(pose: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose and intrinsics as a request or reply carries them (their fp32 round trip):
    what the other drone computes with."""
    p = np.array(pose, np.float64, copy=True)
    p[:3, :4] = p[:3, :4].astype(np.float32)
    k = np.frombuffer(_intrinsics_frame(K), "<f4").astype(np.float64)
    return p, np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])


def mask_bytes(cells: int) -> int:
    """Bytes of a bitmask over ``cells`` cells (one bit each)."""
    return -(-cells // 8)


def needed_request_bytes(receiver_cells: int) -> int:
    """A ``send="needed"`` request: a header, the receiver's pose estimate and intrinsics,
    and the bitmask of the cells it wants (its dirt estimate)."""
    return HEADER_BYTES + POSE_BYTES + INTRINSICS_BYTES + mask_bytes(receiver_cells)


def switch_cell_bits(stages: list[tuple[int, int, int]], grid: tuple[int, int]) -> int:
    """Switch bits that travel with one feature cell of ``grid``: 2 per channel and 2 x 2
    window of each local stage ((channels, height, width) of its pooled output) that the
    cell covers."""
    return sum(c * (h // grid[0]) * (w // grid[1]) * 2 for c, h, w in stages)


def needed_reply_bytes(cells: int, channels: int, codec: str, switch_bits: int) -> int:
    """A ``send="needed"`` reply of ``cells`` cells (``CellReply``): their features (the
    codec over a (channels, 1, cells) map, int8 with its range per channel, plus the
    header), per cell the receiver cell it fills (int16) and its two votes (uint8), and
    the cells' pooling switches (``switch_bits`` each, packed)."""
    return (Codec(codec).message_bytes((channels, 1, cells)) + 4 * cells
            + -(-cells * switch_bits // 8))


class CellReply:
    """The wire form of a ``send="needed"`` reply's cell list: frames [cells int16 (M,)
    receiver cell indices, strictly increasing; votes uint8 (2, M) match and no-match
    votes; then the feature codec's frames of a (channels, 1, M) map]. ``decode`` checks
    every frame against ``grid_cells`` and ``channels`` and raises ``WireError`` naming
    what is wrong: a peer's malformed list is dropped, never fused."""

    def __init__(self, codec: str, channels: int, grid_cells: int, max_votes: int) -> None:
        self.codec = Codec(codec)
        self.channels, self.grid_cells, self.max_votes = channels, grid_cells, max_votes

    def encode(self, cells: np.ndarray, votes: np.ndarray, features: torch.Tensor
               ) -> list[bytes]:
        """cells int (M,) increasing, votes int (2, M), features float32 (channels, M)."""
        m = len(cells)
        return ([np.asarray(cells, "<i2").tobytes(), np.asarray(votes, np.uint8).tobytes()]
                + self.codec.encode(features.reshape(self.channels, 1, m)))

    def decode(self, frames: list[bytes]) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
        """(cells int64 (M,), votes int64 (2, M), features float32 (channels, M))."""
        if len(frames) < 2:
            raise WireError(f"cell reply has {len(frames)} frames, expected at least 2")
        if len(frames[0]) % 2:
            raise WireError(f"cell list of {len(frames[0])} bytes: not whole int16 indices")
        cells = np.frombuffer(frames[0], "<i2").astype(np.int64)
        m = len(cells)
        if m and (cells.min() < 0 or cells.max() >= self.grid_cells):
            raise WireError(f"cell list names cells outside 0..{self.grid_cells - 1}")
        if m > 1 and (np.diff(cells) <= 0).any():
            raise WireError("cell list is not strictly increasing (a repeated or unordered "
                            "cell)")
        if len(frames[1]) != 2 * m:
            raise WireError(f"votes frame holds {len(frames[1])} bytes, expected {2 * m} for "
                            f"{m} cells")
        votes = np.frombuffer(frames[1], np.uint8).astype(np.int64).reshape(2, m)
        if m and (votes.sum(0) > self.max_votes).any():
            raise WireError(f"a cell's votes sum past the {self.max_votes} pixels of a cell")
        features = self.codec.decode(list(frames[2:]), (self.channels, 1, m))
        return cells, votes, features.reshape(self.channels, m)


def key_bytes(key_dim: int, codec: str) -> int:
    """Bytes of one key (handshake) message: int8 adds its key's scale and offset (fp32),
    as a feature message adds its channels'."""
    return Codec(codec).message_bytes((1, 1, key_dim))


class MessageSizes(NamedTuple):
    """The bytes of a swarm's messages (``message_sizes``): a whole feature reply (with
    the sender's pooling switches and, registered, its pose, intrinsics and depth), a
    feature request, one key message (with ``observe_poses``, the sender's pose too), and
    with ``send="needed"`` the switch bits one reply cell carries (``needed_reply_bytes``
    sizes a reply from them)."""

    feature: int
    request: int
    key: int
    switch_bits: int = 0


def message_sizes(channels: int, grid: tuple[int, int], stages: list[tuple[int, int, int]],
                  key_dim: int, codec: str, key_codec: str, *, peer_switches: bool,
                  registered: bool = False, depth_shape: tuple[int, int] = (0, 0),
                  send: str = "all", observe_poses: bool = False) -> MessageSizes:
    """Every message size of a swarm whose MAIN has ``channels`` feature channels on
    ``grid`` and local pooling stages ``stages`` ((channels, height, width) each), whose
    features travel with ``codec`` and keys of ``key_dim`` with ``key_codec``."""
    feature = feature_bytes(channels, *grid, codec)
    if peer_switches:  # the sender's local pooling switches too
        feature += switch_bytes(stages)
    if registered:  # the sender's pose, intrinsics and sub-sampled depth too
        feature += registration_bytes(depth_shape)
    key = key_bytes(key_dim, key_codec) + (POSE_BYTES if observe_poses else 0)
    if send != "needed":
        return MessageSizes(feature, HEADER_BYTES, key)  # a request is its header alone
    # a request also carries the receiver's pose and cell mask, a reply only the cells
    # it fills (its size per pair and step)
    return MessageSizes(feature, needed_request_bytes(grid[0] * grid[1]), key,
                        switch_cell_bits(stages, grid) if peer_switches else 0)


def apply_codec(x: torch.Tensor, codec: str) -> torch.Tensor:
    """What the receiver gets for ``x`` (..., C, H, W) sent with ``codec`` (float32 out).

    int8 is per-channel affine quantization: each channel's range maps to 0..255.
    """
    if codec == "fp32":
        return x
    if codec == "fp16":
        return x.half().float()
    if codec == "int8":
        return dequantize_int8(*quantize_int8(x)).view_as(x)
    raise ConfigError(f"unknown codec {codec!r}; expected one of {CODECS}")


def quantize_int8(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The int8 codec's wire form of ``x`` (..., C, H, W): per channel, codes uint8
    (..., C, H*W) and the float32 offset and scale (..., C, 1) that map 0..255 back onto
    the channel's range (what the swarm runtime sends, and what ``apply_codec`` rounds
    through). An empty map (a ``send="needed"`` reply of no cell) has offset 0, scale 1."""
    flat = x.flatten(-2)
    if flat.shape[-1] == 0:
        return (flat.to(torch.uint8), flat.new_zeros(*flat.shape[:-1], 1),
                flat.new_ones(*flat.shape[:-1], 1))
    lo = flat.amin(-1, keepdim=True)
    hi = flat.amax(-1, keepdim=True)
    scale = (hi - lo).clamp_min(1e-8) / 255.0
    q = torch.round((flat - lo) / scale).clamp(0, 255).to(torch.uint8)
    return q, lo, scale


def dequantize_int8(q: torch.Tensor, lo: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """float32 (..., C, H*W) values of ``quantize_int8``'s codes."""
    return q.float() * scale + lo


class WireError(ValueError):
    """A received frame that is not what its codec sends (count, length or a non-finite
    int8 range): the receiver drops the message and counts it, never crashes."""


#: ``Header.kind`` values: what the message is.
KINDS = ("key", "feature_request", "cell_request", "feature_reply", "cell_reply")
_HEADER = struct.Struct("<4sBBBBHHIIHHHHI")
_MAGIC, _VERSION = b"MAIN", 1
assert _HEADER.size == HEADER_BYTES


class Header(NamedTuple):
    """The fixed 32 bytes that open every message: what it is (``KINDS``), the codec of
    its features (``CODECS``; a message without features names the link's), the sender
    and receiver drones, the timestep it describes, the request it answers (0 for a key),
    the (channels, rows, cols) of the feature map it carries (0s for none), and how many
    payload frames of how many bytes in all follow it. Little-endian: magic ``MAIN``,
    version, kind, codec, 1 spare byte, sender, receiver (uint16), timestep, request id
    (uint32), channels, rows, cols, frames (uint16), payload bytes (uint32)."""

    kind: str
    codec: str
    sender: int
    receiver: int
    t: int
    request: int = 0
    shape: tuple[int, int, int] = (0, 0, 0)

    def encode(self, payload: list[bytes]) -> list[bytes]:
        """The message: this header (its frame and byte counts from ``payload``), then
        ``payload``."""
        return [_HEADER.pack(_MAGIC, _VERSION, KINDS.index(self.kind),
                             CODECS.index(self.codec), 0, self.sender, self.receiver,
                             self.t, self.request, *self.shape, len(payload),
                             sum(len(f) for f in payload))] + list(payload)

    @staticmethod
    def decode(frames: list[bytes]) -> tuple[Header, list[bytes]]:
        """(header, payload frames) of a received message; WireError names a header that
        is not one (length, magic, version, kind, codec) or a payload that is not the
        frames and bytes it announces."""
        if not frames or len(frames[0]) != HEADER_BYTES:
            raise WireError(f"message header of {len(frames[0]) if frames else 0} bytes, "
                            f"expected {HEADER_BYTES}")
        (magic, version, kind, codec, _, sender, receiver, t, request, c, h, w, count,
         size) = _HEADER.unpack(frames[0])
        if magic != _MAGIC or version != _VERSION:
            raise WireError(f"not a main-env message header (magic {magic!r}, version "
                            f"{version}; expected {_MAGIC!r}, {_VERSION})")
        if kind >= len(KINDS) or codec >= len(CODECS):
            raise WireError(f"header names kind {kind} and codec {codec}; expected below "
                            f"{len(KINDS)} and {len(CODECS)}")
        payload = list(frames[1:])
        if len(payload) != count or sum(len(f) for f in payload) != size:
            raise WireError(f"header announces {count} frames of {size} bytes; "
                            f"{len(payload)} frames of {sum(len(f) for f in payload)} "
                            f"bytes followed")
        return Header(KINDS[kind], CODECS[codec], sender, receiver, t, request,
                      (c, h, w)), payload


_DTYPES = {"fp32": np.float32, "fp16": np.float16}


@dataclass(frozen=True)
class Codec:
    """One wire format: what a message of a float32 tensor (C, H, W) is on the wire
    (``encode``: frames of bytes), what the receiver gets back (``decode``, which checks
    every frame), and its size. The simulated link applies ``apply`` (equal to
    decode(encode(x))) and charges ``message_bytes``; the swarm runtime sends the same
    frames. A key of D numbers travels as shape (1, 1, D): int8 keys carry one range."""

    name: str

    def __post_init__(self) -> None:
        if self.name not in CODECS:
            raise ConfigError(f"unknown codec {self.name!r}; expected one of {CODECS}")

    def encode(self, x: torch.Tensor) -> list[bytes]:
        if self.name in _DTYPES:
            return [x.detach().numpy().astype(_DTYPES[self.name]).tobytes()]
        q, lo, scale = quantize_int8(x)
        return [q.numpy().tobytes(), lo.numpy().tobytes(), scale.numpy().tobytes()]

    def decode(self, frames: list[bytes], shape: tuple[int, int, int]) -> torch.Tensor:
        """float32 ``shape`` from ``encode``'s frames; WireError names what is wrong."""
        c, h, w = shape
        want = self.frame_lengths(shape)
        if len(frames) != len(want):
            raise WireError(f"{self.name} message has {len(frames)} frames, expected "
                            f"{len(want)}")
        for i, (f, n) in enumerate(zip(frames, want, strict=True)):
            if len(f) != n:
                raise WireError(f"{self.name} frame {i} holds {len(f)} bytes, expected {n}")
        if self.name in _DTYPES:
            x = np.frombuffer(frames[0], _DTYPES[self.name]).reshape(shape)
            return torch.from_numpy(x.astype(np.float32))
        lo = np.frombuffer(frames[1], np.float32).reshape(c, 1)
        scale = np.frombuffer(frames[2], np.float32).reshape(c, 1)
        if not (np.isfinite(lo).all() and np.isfinite(scale).all() and (scale >= 0).all()):
            raise WireError("int8 message with a non-finite or negative range")
        q = torch.from_numpy(np.frombuffer(frames[0], np.uint8).reshape(c, h * w).copy())
        return dequantize_int8(q, torch.from_numpy(lo.copy()),
                               torch.from_numpy(scale.copy())).view(shape)

    def frame_lengths(self, shape: tuple[int, int, int]) -> list[int]:
        c, h, w = shape
        if self.name in _DTYPES:
            return [c * h * w * np.dtype(_DTYPES[self.name]).itemsize]
        return [c * h * w, 4 * c, 4 * c]  # codes, then per-channel offset and scale

    def message_bytes(self, shape: tuple[int, int, int]) -> int:
        """Bytes of one message: the frames plus the fixed header."""
        return HEADER_BYTES + sum(self.frame_lengths(shape))

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """What the receiver gets for ``x`` (..., C, H, W): decode(encode(x)), computed in
        place of the round trip (tests/test_swarm.py checks they are equal)."""
        return apply_codec(x, self.name)


def apply_key_codec(keys: np.ndarray, codec: str) -> np.ndarray:
    """What a receiver gets for keys float32 (..., D) sent with ``codec`` (int8: one range
    per key)."""
    keys = np.asarray(keys, np.float32)
    if codec in ("fp32", "fp16"):  # numpy rounds to half exactly as torch does
        return keys.copy() if codec == "fp32" else keys.astype(np.float16).astype(np.float32)
    x = torch.from_numpy(np.ascontiguousarray(keys)).reshape(-1, 1, 1, keys.shape[-1])
    return apply_codec(x, codec).reshape(keys.shape).numpy()


def after_keys(budget, n: int, key_message_bytes: int):
    """What a per-agent budget (bytes, scalar or array; None: unlimited, inf) leaves for
    feature messages once the N-1 keys each agent receives are paid: keys are charged
    first, so every budget rule (``grant``, action masks) starts from this."""
    if budget is None:
        return np.inf
    return np.asarray(budget, dtype=float) - (n - 1) * key_message_bytes


def grant(requests: np.ndarray, message_bytes: int, link: LinkConfig,
          budgets: np.ndarray | None = None, key_message_bytes: int = 0,
          order: np.ndarray | None = None) -> np.ndarray:
    """Apply the budget rule. requests: bool (..., N, N) with requests[a, b] = a asks b
    (the diagonal is ignored; leading axes are independent swarms). message_bytes: one
    size for every message, or (``send="needed"``) per pair (..., N, N). budgets: per-agent
    budgets (N,) or (..., N) overriding the config's. ``key_message_bytes``: one key's
    bytes; the N-1 keys each agent receives are charged first. ``order`` int (..., N): the
    receivers in the order the swarm's budgets serve them (None: ascending index).
    Returns granted bool (..., N, N).

    Every feature message has the same size, so the rule is counting: an agent's k-th
    request (in peer order) fits its budget iff k messages do, and a request within its
    agent's budget is granted iff the swarm's budgets (``swarm_budget`` bytes,
    ``swarm_replies`` messages) hold every such request up to it (receivers in ``order``).
    Comparing k * message_bytes with what is left is exact (whole numbers of bytes), so
    this equals granting one message at a time."""
    requests = np.asarray(requests, bool)
    n = requests.shape[-1]
    req = requests & ~np.eye(n, dtype=bool)
    left = after_keys(budgets if budgets is not None else link.bandwidth_budget, n,
                      key_message_bytes)
    left = np.broadcast_to(left, req.shape[:-1])[..., None]
    per_pair = np.ndim(message_bytes) > 0
    size = np.broadcast_to(np.asarray(message_bytes, float), req.shape)
    if per_pair:  # send="needed": each message its own size, in the same order
        fits = req & (np.cumsum(req * size, -1) <= left)
    else:
        fits = req & (np.cumsum(req, -1) * float(message_bytes) <= left)
    if link.swarm_budget is None and link.swarm_replies is None:
        return fits
    if order is not None:  # the swarm's budgets serve the receivers in this order
        rows = np.broadcast_to(np.asarray(order)[..., None], fits.shape)
        fits, size = np.take_along_axis(fits, rows, -2), np.take_along_axis(size, rows, -2)
    flat = fits.reshape(*fits.shape[:-2], n * n)
    ok = flat
    if link.swarm_budget is not None:
        # the swarm pays every agent's keys first
        swarm_left = float(link.swarm_budget) - n * (n - 1) * key_message_bytes
        ok = ok & (np.cumsum(flat * size.reshape(flat.shape), -1) <= swarm_left)
    if link.swarm_replies is not None:
        ok = ok & (np.cumsum(flat, -1) <= link.swarm_replies)
    out = ok.reshape(fits.shape)
    if order is not None:
        back = np.broadcast_to(np.argsort(order, -1)[..., None], fits.shape)
        out = np.take_along_axis(out, back, -2)
    return out


@dataclass(frozen=True)
class StepBytes:
    """One step's bytes per agent (int64 (N,)) and on the whole link."""

    received: np.ndarray  # delivered features + the N-1 keys
    feature_received: np.ndarray
    sent: np.ndarray  # granted features (delivered or lost) + the agent's key to each peer
    lost: np.ndarray  # granted features the link dropped, by receiver
    total: int | np.ndarray  # every granted feature message and every key


def account(granted: np.ndarray, delivered: np.ndarray, message_bytes: int,
            key_message_bytes: int, request_bytes: int = 0) -> StepBytes:
    """The byte accounting of a step with ``granted`` and ``delivered`` bool (..., N, N)
    (row: receiver, column: sender; leading axes are independent swarms, whose ``total``
    is then an array), ``message_bytes`` one size or per pair (..., N, N) (a pair's
    message counts at its sender as sent); sent = received + lost (+ requests) over the
    swarm.
    ``request_bytes`` (a header; with ``send="needed"`` also the receiver's pose and cell
    mask) is counted as sent by the receiver of each granted message and in the total;
    requests are never charged as received (the reward's penalty is on what arrives)."""
    n = granted.shape[-1]
    keys = (n - 1) * key_message_bytes
    size = np.asarray(message_bytes, np.int64)  # one size, or per pair (send="needed")
    asks = granted.sum(-1) * request_bytes
    feat = (delivered * size).sum(-1)
    total = (granted * size).sum((-2, -1)) + asks.sum(-1) + n * keys
    return StepBytes(received=feat + keys, feature_received=feat,
                     sent=(granted * size).sum(-2) + asks + keys,
                     lost=((granted & ~delivered) * size).sum(-1),
                     total=int(total) if np.ndim(total) == 0 else total)
