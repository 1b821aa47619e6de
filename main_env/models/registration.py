"""The registered warp: a sender's feature cells placed in a receiver's grid by pose and
depth, the one geometric alignment every registered mode, the environment and the swarm
runtime share (OpenCOOD's descendants share one ``warp_affine_simple`` the same way).

Every pixel of the sender with a depth reading is unprojected with the sender's depth and
its own pose estimate, and projected into the receiver's image with the receiver's pose
estimate (the request carries it). Each receiver pixel keeps the nearest surface that
lands on it (a z-buffer: a farther point behind it is occluded from the receiver). A
receiver cell (``stride`` x ``stride`` pixels) then takes the sender cell most of its
pixels received, as the ground-truth cell correspondences do (``data/correspond.py``),
with the pixels that received nothing as the vote of "no match".

The result is an *alignment* record, what ``MAIN.match`` gives for the learned mode:
per receiver cell the sender cell's index (``NO_MATCH`` = the sender's cell count where
nothing landed), the winning cell's share of the cell's pixels as the match score, and
the share that received nothing as the no-match score. ``MAIN.fuse`` takes a peer's
cell where its score beats its no-match score, as it does for the learned mode and for
forced (true) correspondences.

``refine_pose`` is ``"pose+learned"``'s correction of a noisy pose: MAIN's distance volume
restricted to a window of the sender's cells around the warp's prediction (RAFT's local
lookup), matched on the receiver's clean cells, and a robust perspective-n-point fit;
``register`` is the one entry point both the environment and the drone processes call.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from main_env.data.correspond import unproject
from main_env.data.schema import SensorRecord


class Alignment(NamedTuple):
    """Per receiver cell (Hs, Ws): ``index`` int64 into the sender's flattened cells
    (``no_match`` where none), ``score`` float32 match score, ``nomatch`` float32."""

    index: np.ndarray
    score: np.ndarray
    nomatch: np.ndarray


#: A registered reply's depth map is the sender's sub-sampled by this factor per axis
#: (fp16): on the demo test pairs a warp from it matches 98.8 % of the truly matched
#: cells within one cell, against 99.7 % from the whole map, at a quarter of its bytes.
DEPTH_FACTOR = 2


def matched_index(index: np.ndarray, no_match: int) -> np.ndarray:
    """``index`` with its no-match entries (``no_match``, one past the sender's cells)
    set to cell 0: a cell that matched nothing keeps a valid index for gathers, and its
    score (0) and no-match share keep selection from taking it."""
    return np.where(index < no_match, index, 0)


def cell_stride(image_height: int, grid: tuple[int, int]) -> int:
    """Pixels per feature cell along each axis: an image of ``image_height`` rows over a
    feature grid (Hs, Ws) (square cells; the SegNet's stride at MAIN's insertion point)."""
    return image_height // grid[0]


def received_geometry(sender: SensorRecord, factor: int = DEPTH_FACTOR) -> SensorRecord:
    """What a receiver gets of a sender's geometry in a registered reply: its pose
    estimate as float32, and its depth map sub-sampled by ``factor`` (the pixel at the
    centre of each ``factor`` x ``factor`` block) as float16, with the intrinsics of that
    smaller map (the image is not part of it: ``rgb`` is empty). ``env/comm.py`` counts
    these bytes (``registration_bytes``)."""
    o = factor // 2
    depth = sender.depth[o::factor, o::factor].astype(np.float16).astype(np.float32)
    K = np.array(sender.K, np.float64, copy=True)
    K[:2, :2] /= factor
    K[:2, 2] = (K[:2, 2] - o - 0.5) / factor + 0.5
    pose = np.array(sender.pose, np.float64, copy=True)
    pose[:3] = pose[:3].astype(np.float32)
    return SensorRecord(np.zeros((0, 0, 3), np.uint8), depth, pose,
                        K.astype(np.float32).astype(np.float64), sender.t)


def project(points: np.ndarray, pose: np.ndarray, K: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points float64 (P, 3) into a camera at ``pose`` (world-from-camera) with
    intrinsics ``K``: (u, v, z) float64 (P,) pixel coordinates and depth (nan for points
    that are not finite)."""
    inv = np.linalg.inv(pose)
    cam = points @ inv[:3, :3].T + inv[:3, 3]
    z = cam[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = K[0, 0] * cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    return u, v, z


def warp(sender: SensorRecord, receiver_pose: np.ndarray, receiver_K: np.ndarray,
         receiver_shape: tuple[int, int], stride: int, fill_passes: int = 2,
         sender_stride: int | None = None) -> Alignment:
    """The sender's cells in the receiver's grid (see the module docstring).

    sender: the sender's sensor record (its depth and pose estimate); receiver_pose
    float64 (4, 4) and receiver_K float64 (3, 3): the receiver's pose estimate and
    intrinsics; receiver_shape: its image (H, W); stride: pixels per feature cell;
    fill_passes: 3 x 3 hole fills (see ``_fill``); sender_stride: depth pixels per
    sender cell (default ``stride``: a depth map of the camera's size; smaller for a
    sub-sampled depth map, whose ``K`` is scaled with it)."""
    hb, wb = sender.depth.shape
    ha, wa = receiver_shape
    sstride = stride if sender_stride is None else sender_stride
    if hb % sstride or wb % sstride or ha % stride or wa % stride:
        raise ValueError(f"image sizes {sender.depth.shape} and {receiver_shape} must be "
                         f"multiples of the strides {sstride} and {stride}")
    hsb, wsb, hsa, wsa = hb // sstride, wb // sstride, ha // stride, wa // stride
    nm = hsb * wsb
    cells_a = hsa * wsa
    area = stride * stride
    pts = unproject(sender.depth, sender.K, sender.pose)
    u, v, z = project(pts, receiver_pose, receiver_K)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(z) & (z > 1e-3) & (u >= 0) & (u < wa) & (v >= 0) & (v < ha)
    src = np.flatnonzero(ok)
    index = np.full(cells_a, nm, np.int64)
    score = np.zeros(cells_a, np.float32)
    covered = np.zeros(cells_a, np.int64)
    if src.size:
        pix = v[src].astype(np.int64) * wa + u[src].astype(np.int64)
        # z-buffer: per receiver pixel the nearest sender pixel (sorted by pixel, then depth)
        order = np.lexsort((z[src], pix))
        pix, first = np.unique(pix[order], return_index=True)
        zbuf = np.full(ha * wa, np.inf)
        hit = np.full(ha * wa, -1, np.int64)
        zbuf[pix] = z[src[order[first]]]
        hit[pix] = src[order[first]]
        zbuf, hit = _fill(zbuf.reshape(ha, wa), hit.reshape(ha, wa), fill_passes)
        pix = np.flatnonzero(hit >= 0)
        winner = hit.ravel()[pix]
        sender_cell = (winner // wb) // sstride * wsb + (winner % wb) // sstride
        cell = (pix // wa) // stride * wsa + (pix % wa) // stride
        # votes per (receiver cell, sender cell); per receiver cell the most voted
        pair, votes = np.unique(cell * nm + sender_cell, return_counts=True)
        rc, sc = np.divmod(pair, nm)
        best = np.lexsort((-votes, rc))  # per receiver cell, most votes first
        rc_sorted = rc[best]
        keep = best[np.r_[True, rc_sorted[1:] != rc_sorted[:-1]]]
        index[rc[keep]] = sc[keep]
        score[rc[keep]] = votes[keep] / area
        covered = np.bincount(cell, minlength=cells_a)
    nomatch = ((area - covered) / area).astype(np.float32)
    return Alignment(index.reshape(hsa, wsa), score.reshape(hsa, wsa),
                     nomatch.reshape(hsa, wsa))


def within_one_cell(index: np.ndarray, truth: np.ndarray, grid_b: tuple[int, int],
                    cells: np.ndarray | None = None) -> float:
    """Share of the receiver cells with a true match (``truth`` int64 (Hs, Ws), NO_MATCH =
    the sender's cell count) whose ``index`` lies within one cell of it (Chebyshev), over
    ``cells`` bool (Hs, Ws) if given; nan where no such cell exists."""
    hsb, wsb = grid_b
    has = truth != hsb * wsb
    if cells is not None:
        has &= cells
    if not has.any():
        return float("nan")
    off = np.maximum(np.abs(index // wsb - truth // wsb), np.abs(index % wsb - truth % wsb))
    return float(((off <= 1) & has & (index != hsb * wsb)).sum() / has.sum())


def _fill(zbuf: np.ndarray, hit: np.ndarray, passes: int) -> tuple[np.ndarray, np.ndarray]:
    """Close the splatting holes of a forward warp: where the receiver is nearer the
    surface than the sender, one sender pixel spans more than one receiver pixel and the
    pixels between splats receive nothing (on the demo data a third of the truly matched
    cells lost their vote to such holes). Each pass gives every empty receiver pixel the
    nearest surface among its 3 x 3 neighbours; a pass reaches one pixel farther, so
    ``passes`` closes holes of a scale up to about ``1 + 2 * passes``, and widens a true
    no-match region's edge by at most ``passes`` pixels (under a cell)."""
    h, w = zbuf.shape
    for _ in range(passes):
        empty = hit < 0
        if not empty.any():
            break
        zp = np.pad(zbuf, 1, constant_values=np.inf)
        hp = np.pad(hit, 1, constant_values=-1)
        zs = np.stack([zp[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)])
        hs = np.stack([hp[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)])
        k = zs.argmin(0)
        near = np.take_along_axis(zs, k[None], 0)[0]
        src = np.take_along_axis(hs, k[None], 0)[0]
        zbuf = np.where(empty, near, zbuf)
        hit = np.where(empty, src, hit)
    return zbuf, hit


class Refinement(NamedTuple):
    """What ``refine_pose`` found: the receiver's pose re-estimated (float64 (4, 4)
    world-from-camera, or None when it kept the estimate), the windowed matches it was
    fitted to and how many of them the robust fit kept."""

    pose: np.ndarray | None
    matches: int
    inliers: int


def window_matches(fa: np.ndarray, fb: np.ndarray, predicted: np.ndarray, cells: np.ndarray,
                   radius: int, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """MAIN's distance volume restricted to a (2 radius + 1)^2 window of the sender's
    cells around each predicted cell (RAFT's local correlation lookup), for the receiver
    cells ``cells`` bool (Hs, Ws): fa, fb float32 (K, Hs, Ws) the two drones' features,
    predicted int64 (Hs, Ws) the pose warp's sender cell. A cell keeps its nearest window
    cell when that beats MAIN's no-match distance |f_A| and, by ``ratio``, the nearest
    cell that is not its neighbour (Lowe's test: a repeated texture gives no match).
    Returns (receiver cells, sender cells) int64 (M,), flat indices."""
    k, hs, ws = fb.shape
    rc = np.flatnonzero(cells.ravel())
    if rc.size == 0:
        return rc, rc
    py, px = np.divmod(predicted.ravel()[rc], ws)
    d = np.arange(-radius, radius + 1)
    wy = py[:, None, None] + d[None, :, None]
    wx = px[:, None, None] + d[None, None, :]
    inside = ((wy >= 0) & (wy < hs) & (wx >= 0) & (wx < ws)).reshape(rc.size, -1)
    sc = (np.clip(wy, 0, hs - 1) * ws + np.clip(wx, 0, ws - 1)).reshape(rc.size, -1)
    a = fa.reshape(k, -1)[:, rc].T  # (M, K)
    b = fb.reshape(k, -1).T[sc]  # (M, W, K)
    dist = np.linalg.norm(b - a[:, None], axis=-1)
    dist[~inside] = np.inf
    j = dist.argmin(1)
    best = dist[np.arange(rc.size), j]
    # the runner-up away from the best cell's neighbours (features vary smoothly, so a
    # neighbour of the right cell is no rival)
    side = 2 * radius + 1
    jy, jx = np.divmod(j, side)
    oy, ox = np.divmod(np.arange(side * side), side)
    near = (np.abs(oy[None] - jy[:, None]) <= 1) & (np.abs(ox[None] - jx[:, None]) <= 1)
    second = np.where(near, np.inf, dist).min(1)
    keep = (best < np.linalg.norm(a, axis=1)) & (best < ratio * second)
    return rc[keep], sc[np.arange(rc.size), j][keep]


def cell_points(geometry: SensorRecord, cells: np.ndarray, grid: tuple[int, int]
                ) -> np.ndarray:
    """World points float64 (M, 3) of sender cells (flat indices into ``grid``) from the
    sender's (received) depth map and pose: the median depth of each cell's pixels,
    unprojected at the cell's centre; nan where the cell has no reading."""
    hs, ws = grid
    h, w = geometry.depth.shape
    sy, sx = h // hs, w // ws
    cy, cx = np.divmod(cells, ws)
    block = geometry.depth.reshape(hs, sy, ws, sx).transpose(0, 2, 1, 3).reshape(hs * ws, -1)
    vals = np.where(np.isfinite(block[cells]), block[cells], np.nan)
    z = np.full(cells.size, np.nan)
    some = ~np.isnan(vals).all(1)
    z[some] = np.nanmedian(vals[some], axis=1)
    u, v = (cx + 0.5) * sx, (cy + 0.5) * sy
    K = geometry.K
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return cam @ geometry.pose[:3, :3].T + geometry.pose[:3, 3]


def global_matches(fa: np.ndarray, fb: np.ndarray, cells: np.ndarray, ratio: float = 0.8
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``window_matches`` over all of the sender's cells (MAIN's whole raw distance
    volume, without a prediction): for a pose error past the window."""
    k = fa.shape[0]
    rc = np.flatnonzero(cells.ravel())
    if rc.size < 2:
        return rc[:0], rc[:0]
    a = fa.reshape(k, -1)[:, rc].T.astype(np.float64)
    b = fb.reshape(k, -1).T.astype(np.float64)
    d2 = (a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None]
    dist = np.sqrt(np.maximum(d2, 0))
    j = dist.argmin(1)
    best = dist[np.arange(rc.size), j]
    hs, ws = fb.shape[1:]
    by, bx = np.divmod(j, ws)
    cy, cx = np.divmod(np.arange(hs * ws), ws)
    near = (np.abs(cy[None] - by[:, None]) <= 1) & (np.abs(cx[None] - bx[:, None]) <= 1)
    second = np.where(near, np.inf, dist).min(1)
    keep = (best < np.linalg.norm(a, axis=1)) & (best < ratio * second)
    return rc[keep], j[keep]


def _pnp(rc: np.ndarray, sc: np.ndarray, geometry: SensorRecord, grid_b: tuple[int, int],
         ws: int, stride: int, pose: np.ndarray, K: np.ndarray, min_inliers: int
         ) -> tuple[np.ndarray | None, int]:
    """The receiver's pose from matches (receiver cells ``rc``, sender cells ``sc``) by
    OpenCV's RANSAC perspective-n-point, seeded with ``pose``, inliers within one cell:
    (world-from-camera pose or None, inliers)."""
    import cv2

    pts = cell_points(geometry, sc, grid_b)
    ok = np.isfinite(pts).all(1)
    rc, pts = rc[ok], pts[ok]
    if rc.size < min_inliers:
        return None, 0
    ry, rx = np.divmod(rc, ws)
    uv = np.stack([(rx + 0.5) * stride, (ry + 0.5) * stride], 1).astype(np.float64)
    cam_from_world = np.linalg.inv(pose)
    rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
    tvec = cam_from_world[:3, 3].reshape(3, 1).copy()
    found, rvec, tvec, inl = cv2.solvePnPRansac(
        pts, uv, K, None, rvec, tvec, useExtrinsicGuess=True, iterationsCount=200,
        reprojectionError=float(stride), confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    n_in = 0 if inl is None else len(inl)
    if not found or n_in < min_inliers:
        return None, n_in
    rot, _ = cv2.Rodrigues(rvec)
    out = np.eye(4)
    out[:3, :3] = rot.T
    out[:3, 3] = (-rot.T @ tvec).ravel()
    return out, n_in


def refine_pose(fa: np.ndarray, fb: np.ndarray, first: Alignment, clean: np.ndarray,
                receiver_pose: np.ndarray, receiver_K: np.ndarray, geometry: SensorRecord,
                stride: int, radius: int, min_inliers: int = 12,
                max_shift_m: float = 25.0) -> Refinement:
    """Re-estimate the receiver's pose from MAIN's own features, in three stages:
    windowed matches (``window_matches``, ``radius``) of the receiver's ``clean`` cells
    that the first warp matched, with their sender cells' world points (``cell_points``)
    fitted by a robust perspective-n-point (``_pnp``); where that fails (a pose error past
    the window), the same from matches over all the sender's cells (``global_matches``);
    then, from the warp with the new pose, a fit to windowed matches of radius 2 (the
    matches are more often right once the prediction is close). A fit with fewer than
    ``min_inliers`` inliers or a position more than ``max_shift_m`` from the estimate is
    refused (pose None). fa, fb: float32 (K, Hs, Ws); first: the warp with the
    receiver's estimate; clean: bool (Hs, Ws) cells outside its dirt estimate."""
    hs, ws = first.index.shape
    grid_b = fb.shape[1:]
    shape = (hs * stride, ws * stride)
    sstride = geometry.depth.shape[0] // grid_b[0]
    usable = clean & (first.score > first.nomatch)
    rc, sc = window_matches(fa, fb, first.index, usable, radius)
    matches = int(rc.size)
    pose, n_in = _pnp(rc, sc, geometry, grid_b, ws, stride, receiver_pose, receiver_K,
                      min_inliers)
    if pose is None:
        rc, sc = global_matches(fa, fb, clean)
        matches += int(rc.size)
        pose, n_in = _pnp(rc, sc, geometry, grid_b, ws, stride, receiver_pose, receiver_K,
                          min_inliers)
    if pose is not None and np.linalg.norm(pose[:3, 3] - receiver_pose[:3, 3]) > max_shift_m:
        pose = None
    if pose is None:
        return Refinement(None, matches, n_in)
    again = warp(geometry, pose, receiver_K, shape, stride, sender_stride=sstride)
    rc, sc = window_matches(fa, fb, again.index, clean & (again.score > again.nomatch), 2)
    finer, n_fine = _pnp(rc, sc, geometry, grid_b, ws, stride, pose, receiver_K, min_inliers)
    if finer is not None and np.linalg.norm(finer[:3, 3] - receiver_pose[:3, 3]) <= max_shift_m:
        return Refinement(finer, matches + int(rc.size), n_fine)
    return Refinement(pose, matches, n_in)


#: ``pose+learned`` refuses a peer whose final alignment fewer than this share of the
#: windowed feature matches confirm (``agreement``): on 64 oracle-peer steps of the demo
#: test episodes at 5 m / 5 degrees, the peers it refuses had cost 7.5 points where fused.
MIN_AGREEMENT = 0.3


def agreement(fa: np.ndarray, fb: np.ndarray, al: Alignment, clean: np.ndarray,
              radius: int = 3) -> tuple[float, int]:
    """How well MAIN's features confirm an alignment: over the ``clean`` receiver cells it
    matches, the share whose windowed match (``window_matches``, radius ``radius``) lies
    within one cell of its index, and how many windowed matches there were."""
    usable = clean & (al.score > al.nomatch)
    rc, sc = window_matches(fa, fb, al.index, usable, radius)
    if rc.size == 0:
        return 0.0, 0
    ws = fb.shape[2]
    pred = al.index.ravel()[rc]
    off = np.maximum(np.abs(pred // ws - sc // ws), np.abs(pred % ws - sc % ws))
    return float(np.mean(off <= 1)), int(rc.size)


class Registered(NamedTuple):
    """What ``register`` did beside its alignment: whether it tried a refinement, kept
    the re-estimated pose, and refused the peer as unconfirmed."""

    alignment: Alignment
    tried: bool = False
    kept: bool = False
    refused: bool = False
    agreement: float = float("nan")  # the share of windowed matches that confirm it


#: How ``"pose+learned"`` corrects the warp of a noisy pose: ``"pnp"`` the explicit
#: refinement (``refine_pose``, a peer refused below ``MIN_AGREEMENT``), ``"window"``
#: MAIN's windowed volume and its learned smoothing around the warp's prediction
#: (``models/window.py``), ``"pnp+window"`` the windowed smoothing around the refined
#: pose's warp.
REFINES = ("pnp", "window", "pnp+window")


def register(receiver: SensorRecord, geometry: SensorRecord, alignment: str,
             stride: int, fa: np.ndarray | None = None, fb: np.ndarray | None = None,
             radius: int = 8, refine: str = "pnp", window=None) -> Registered:
    """The registered alignment of a reply's sender into a receiver's grid, the one the
    environment and the drone processes compute: the pose warp of ``geometry`` (what the
    reply carries, ``received_geometry``) with the receiver's own pose estimate, and for
    ``alignment="pose+learned"`` the warp redone from the pose ``refine_pose`` re-estimates
    from MAIN's features ``fa``, ``fb`` (float32 (K, Hs, Ws), the receiver's and the
    sender's as received) where they confirm it better, the peer refused where they
    confirm it on fewer than ``MIN_AGREEMENT`` of the windowed matches. The receiver's
    clean cells are those outside its own dirt estimate (``data/sensors.py``). ``refine``
    (``REFINES``) chooses the correction; ``window`` is the windowed smoother's aligner
    (``models.window.WindowAligner``) where it takes part."""
    from main_env.data.sensors import dirty_cells

    shape = receiver.rgb.shape[:2]
    sstride = stride * geometry.depth.shape[0] // shape[0]
    al = warp(geometry, receiver.pose, receiver.K, shape, stride, sender_stride=sstride)
    if fb is None or fa is None or not np.isfinite(fb).all():
        return Registered(al)
    if alignment != "pose+learned":  # the warp as it is, and how far features confirm it
        clean = ~dirty_cells(receiver, stride)
        return Registered(al, agreement=agreement(fa, fb, al, clean)[0])
    if refine not in REFINES:
        raise ValueError(f"unknown refine {refine!r}; expected one of {REFINES}")
    dirty = dirty_cells(receiver, stride)
    if "window" in refine and window is None:
        raise ValueError(f"refine={refine!r} needs the windowed smoother (window=)")
    if refine == "window":
        return Registered(window(fa, fb, al, dirty), True)
    clean = ~dirty
    ref = refine_pose(fa, fb, al, clean, receiver.pose, receiver.K, geometry, stride, radius)
    agree, kept = agreement(fa, fb, al, clean)[0], False
    if ref.pose is not None:
        again = warp(geometry, ref.pose, receiver.K, shape, stride, sender_stride=sstride)
        better = agreement(fa, fb, again, clean)[0]
        # the re-estimated pose only where MAIN's features confirm it more (with a small
        # error the estimate may already be the better one)
        if better > agree:
            al, agree, kept = again, better, True
    # a peer whose alignment MAIN's features do not confirm is refused: a wrong warp does
    # harm (at 5 m / 5 degrees, -7 points where it stood)
    if agree < MIN_AGREEMENT:
        return Registered(Alignment(al.index, np.zeros_like(al.score),
                                    np.ones_like(al.nomatch)), True, kept, True, agree)
    if refine == "pnp+window":
        al = window(fa, fb, al, dirty)
    return Registered(al, True, kept, agreement=agree)
