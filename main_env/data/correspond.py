"""Ground-truth correspondences between two views, at pixel level and feature-cell level.

For an ordered pair of views (A, B), every pixel of A is unprojected with its depth and
pose to a world point. Points on moving objects are carried along with the object's own
motion (object-local coordinates are invariant), static points stay put. The point is then
projected into B; it matches B's pixel if it lies in front of B's camera and inside its
image, B sees the same object there (instance ids agree) and B's depth agrees within a
tolerance (otherwise the point is occluded in B).

Cell level (stride ``s``): each cell of A's grid takes the B cell most of its s*s pixels
map to, counting "no match" as a vote of its own, so a cell matches only when most of it
is visible in B. ``NO_MATCH`` is the number of targets (Hs*Ws for cells, H*W for pixels).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from main_env.data.schema import Frame


@dataclass(frozen=True)
class ObjectMotion:
    """Poses of the moving objects when A and when B was taken.

    object_ids: int (O,) instance ids; poses_a, poses_b: float64 (O, 4, 4) world-from-object.
    """

    object_ids: np.ndarray
    poses_a: np.ndarray
    poses_b: np.ndarray

    @staticmethod
    def none() -> ObjectMotion:
        return ObjectMotion(np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))


def no_match(height: int, width: int) -> int:
    """The NO_MATCH index of a (height, width) target grid."""
    return height * width


def unproject(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """depth float32 (H, W) -> world points float64 (H*W, 3); non-finite depth gives nan."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    z = depth.astype(np.float64).ravel()
    z = np.where(np.isfinite(z), z, np.nan)
    cam = np.stack([(u.ravel() - K[0, 2]) / K[0, 0] * z, (v.ravel() - K[1, 2]) / K[1, 1] * z, z],
                   axis=1)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def move_points(points: np.ndarray, instance: np.ndarray, motion: ObjectMotion) -> np.ndarray:
    """Carry world points on moving objects from A's time to B's time.

    points: float64 (P, 3); instance: int (P,) instance id of each point.
    """
    if len(motion.object_ids) == 0:
        return points
    rel = motion.poses_b @ np.linalg.inv(motion.poses_a)  # (O, 4, 4) world(A) -> world(B)
    lut = np.full(max(int(instance.max(initial=0)), int(motion.object_ids.max())) + 1, -1)
    lut[motion.object_ids] = np.arange(len(motion.object_ids))
    idx = lut[instance]
    out = points.copy()
    moving = idx >= 0
    if moving.any():
        m = rel[idx[moving]]
        out[moving] = np.einsum("pij,pj->pi", m[:, :3, :3], points[moving]) + m[:, :3, 3]
    return out


def pixel_correspondence(a: Frame, b: Frame, motion: ObjectMotion | None = None,
                         tol_abs: float = 0.1, tol_rel: float = 0.03) -> np.ndarray:
    """int64 (H_A, W_A): for each pixel of A the flat index of B's pixel that sees the same
    surface point, or ``H_B * W_B`` (NO_MATCH)."""
    hb, wb = b.depth.shape
    nm = no_match(hb, wb)
    pts = unproject(a.depth, a.K, a.pose)
    inst_a = a.instance.ravel().astype(np.int64)
    pts = move_points(pts, inst_a, motion or ObjectMotion.none())
    inv = np.linalg.inv(b.pose)
    cam = pts @ inv[:3, :3].T + inv[:3, 3]
    z = cam[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = b.K[0, 0] * cam[:, 0] / z + b.K[0, 2]
        v = b.K[1, 1] * cam[:, 1] / z + b.K[1, 2]
        ok = np.isfinite(z) & (z > 1e-3) & (u >= 0) & (u < wb) & (v >= 0) & (v < hb)
    ui = np.where(ok, np.floor(np.where(ok, u, 0)), 0).astype(np.int64)
    vi = np.where(ok, np.floor(np.where(ok, v, 0)), 0).astype(np.int64)
    target = vi * wb + ui
    db = b.depth.ravel().astype(np.float64)[target]
    with np.errstate(invalid="ignore"):
        ok &= np.abs(db - z) <= tol_abs + tol_rel * z
    ok &= b.instance.ravel()[target] == inst_a
    return np.where(ok, target, nm).reshape(a.depth.shape)


def cell_correspondence(pixel_corr: np.ndarray, shape_b: tuple[int, int],
                        stride: int = 4) -> np.ndarray:
    """Pixel correspondences of A (H_A, W_A) into B (shape_b = (H_B, W_B)) -> int64
    (H_A/stride, W_A/stride) indices into B's flattened cell grid, NO_MATCH = Hs_B*Ws_B."""
    ha, wa = pixel_corr.shape
    hb, wb = shape_b
    hsa, wsa, hsb, wsb = ha // stride, wa // stride, hb // stride, wb // stride
    nm_pix = hb * wb
    nm_cell = hsb * wsb
    pc = pixel_corr.ravel()
    valid = pc != nm_pix
    tb = np.where(valid, (pc // wb) // stride * wsb + (pc % wb) // stride, nm_cell)
    v, u = np.divmod(np.arange(ha * wa), wa)
    ca = (v // stride) * wsa + (u // stride)
    bins = nm_cell + 1
    counts = np.bincount(ca * bins + tb, minlength=hsa * wsa * bins).reshape(hsa * wsa, bins)
    return counts.argmax(axis=1).reshape(hsa, wsa)


def covered_cells(a: Frame, b: Frame, motion: ObjectMotion | None = None,
                  stride: int = 4) -> np.ndarray:
    """bool (H_A/stride, W_A/stride): which of A's cells B's view covers, a true cell
    correspondence that is not NO_MATCH (outside B's view and occluded in B are not)."""
    hb, wb = b.depth.shape
    corr = cell_correspondence(pixel_correspondence(a, b, motion), (hb, wb), stride)
    return corr != (hb // stride) * (wb // stride)


def cell_centres(mask: np.ndarray, stride: int = 4) -> np.ndarray:
    """bool (H/stride, W/stride): a pixel mask read at each cell's centre pixel."""
    return mask[stride // 2::stride, stride // 2::stride]


def episode_motion(episode, t_a: int, t_b: int) -> ObjectMotion:
    """The moving objects of a recorded episode between timesteps t_a and t_b."""
    return ObjectMotion(episode.object_ids.astype(np.int64), episode.object_poses[t_a],
                        episode.object_poses[t_b])


def correspond(episode, view_a: tuple[int, int], view_b: tuple[int, int],
               stride: int | None = 4) -> np.ndarray:
    """Correspondence between views (t, drone) of one episode: cell level with ``stride``,
    pixel level with ``stride=None``."""
    a = episode.frame(*view_a)
    b = episode.frame(*view_b)
    pix = pixel_correspondence(a, b, episode_motion(episode, view_a[0], view_b[0]))
    return pix if stride is None else cell_correspondence(pix, b.depth.shape, stride)


def overlap_fraction(cell_corr: np.ndarray, num_targets: int) -> float:
    """Fraction of A's cells that match a cell of B."""
    return float(np.mean(cell_corr != num_targets))


def view_overlap(a: Frame, b: Frame, motion: ObjectMotion | None = None,
                 step: int = 4) -> float:
    """Fraction of A's pixels that B also sees, estimated on every ``step``-th pixel (the
    same test as :func:`pixel_correspondence`, ``step**2`` times cheaper)."""
    if step < 1:
        raise ValueError(f"step must be a positive integer, got {step}")
    off = step // 2
    K = a.K.copy()
    K[0, 0] /= step
    K[1, 1] /= step
    # Sub-pixel (i + 0.5) must unproject like full pixel (step * i + off + 0.5).
    K[0, 2] = (K[0, 2] - off - 0.5 + step / 2) / step
    K[1, 2] = (K[1, 2] - off - 0.5 + step / 2) / step
    sub = Frame(a.rgb[off::step, off::step], a.depth[off::step, off::step],
                a.semantic[off::step, off::step], a.instance[off::step, off::step],
                a.pose, K, a.t)
    corr = pixel_correspondence(sub, b, motion)
    return float(np.mean(corr != no_match(*b.depth.shape)))
