"""Ground-truth correspondences: static reprojection consistency, moving-object exactness."""

from __future__ import annotations

import numpy as np
import pytest

from main_env.data import schema
from main_env.data.correspond import (
    ObjectMotion,
    cell_correspondence,
    correspond,
    episode_motion,
    pixel_correspondence,
    unproject,
)

H = W = 128


def _matched_points(ep, a, b, motion=True):
    fa, fb = ep.frame(*a), ep.frame(*b)
    mot = episode_motion(ep, a[0], b[0]) if motion else None
    pix = pixel_correspondence(fa, fb, mot).ravel()
    ok = pix != H * W
    xa = unproject(fa.depth, fa.K, fa.pose)
    xb = unproject(fb.depth, fb.K, fb.pose)
    return fa, fb, pix, ok, xa, xb


def test_static_matches_reproject_onto_the_same_surface_point(tiny):
    ep = tiny.episodes[0]
    for a, b in [((3, 0), (2, 0)), ((3, 0), (3, 1)), ((4, 2), (4, 5))]:
        fa, _, pix, ok, xa, xb = _matched_points(ep, a, b)
        static = ok & ~np.isin(fa.instance.ravel(), ep.object_ids)
        if static.sum() < 50:
            continue
        err = np.linalg.norm(xa[static] - xb[pix[static]], axis=1)
        # B's pixel sees the point within about one pixel footprint (z / f) of A's point.
        footprint = fa.depth.ravel()[static] / fa.K[0, 0]
        assert np.median(err / footprint) < 1.0
        assert np.quantile(err / footprint, 0.99) < 4.0


def test_consecutive_frames_overlap_and_self_match_is_identity(tiny):
    ep = tiny.episodes[0]
    f = ep.frame(2, 1)
    pix = pixel_correspondence(f, f, ObjectMotion.none())
    surface = np.isfinite(f.depth)
    assert np.array_equal(pix[surface], np.arange(H * W).reshape(H, W)[surface])
    assert np.all(pix[~surface] == H * W)  # sky never matches
    cells = correspond(ep, (2, 1), (2, 1))
    assert cells.shape == (32, 32)
    grid = np.arange(1024).reshape(32, 32)
    assert np.mean(cells == grid) > 0.9
    seq = correspond(ep, (3, 0), (2, 0))
    assert np.mean(seq != 1024) > 0.3


def _vehicle_in_both(ep):
    for t in range(ep.num_steps - 1):
        a = ep.timestep(t)["instance"]
        b = ep.timestep(t + 1)["instance"]
        for d in range(ep.num_drones):
            for obj, cls in zip(ep.object_ids, ep.object_classes, strict=True):
                if cls not in (schema.CAR, schema.BUS, schema.TRUCK):
                    continue
                if (a[d] == obj).sum() > 30 and (b[d] == obj).sum() > 30:
                    return t, d, int(obj)
    pytest.skip("no vehicle seen in two consecutive frames of this episode")


def test_moving_vehicle_correspondence_is_exact(tiny):
    ep = next(e for e in tiny.episodes if e.split == "train")
    t, d, obj = _vehicle_in_both(ep)
    fa, fb, pix, ok, xa, xb = _matched_points(ep, (t + 1, d), (t, d))
    on_obj = fa.instance.ravel() == obj
    hit = ok & on_obj
    assert hit.sum() > 0.3 * on_obj.sum()
    assert np.all(fb.instance.ravel()[pix[hit]] == obj)
    k = list(ep.object_ids).index(obj)
    inv_a = np.linalg.inv(ep.object_poses[t + 1, k])
    inv_b = np.linalg.inv(ep.object_poses[t, k])
    la = xa[hit] @ inv_a[:3, :3].T + inv_a[:3, 3]
    lb = xb[pix[hit]] @ inv_b[:3, :3].T + inv_b[:3, 3]
    footprint = fa.depth.ravel()[hit] / fa.K[0, 0]
    assert np.median(np.linalg.norm(la - lb, axis=1) / footprint) < 1.0
    # Treating the vehicle as static gets it wrong: it has moved by metres.
    _, _, pix_s, ok_s, _, _ = _matched_points(ep, (t + 1, d), (t, d), motion=False)
    static_hits = ok_s & on_obj
    if static_hits.any():
        ls = xb[pix_s[static_hits]] @ inv_b[:3, :3].T + inv_b[:3, 3]
        la_s = xa[static_hits] @ inv_a[:3, :3].T + inv_a[:3, 3]
        assert np.median(np.linalg.norm(la_s - ls, axis=1)) > np.median(
            np.linalg.norm(la - lb, axis=1)) * 3
    assert static_hits.sum() < hit.sum()


def test_cell_correspondence_votes():
    nm = H * W
    ident = np.arange(H * W).reshape(H, W)
    cells = cell_correspondence(ident, (H, W), 4)
    assert np.array_equal(cells, np.arange(1024).reshape(32, 32))
    none = np.full((H, W), nm)
    assert np.all(cell_correspondence(none, (H, W), 4) == 1024)
    # A cell whose pixels mostly miss is a no-match even if a few pixels match.
    mostly = none.copy()
    mostly[:4, :4][:1] = ident[:4, :4][:1]  # 4 of 16 pixels match
    assert cell_correspondence(mostly, (H, W), 4)[0, 0] == 1024
    # Shifting all pixels by one cell shifts the cell map by one cell.
    shifted = np.full((H, W), nm)
    shifted[:, :-4] = ident[:, 4:]
    c = cell_correspondence(shifted, (H, W), 4)
    assert np.array_equal(c[:, :-1], np.arange(1024).reshape(32, 32)[:, 1:])
    assert np.all(c[:, -1] == 1024)
