"""The AirSim-MAP reader, on a small fixture written in that layout by the test."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from main_env.data.airsim_map import (
    AIRSIM_FROM_CV,
    WORLD_FROM_NED,
    AirSimMap,
    decode_depth,
    encode_depth,
    quat_to_matrix,
)
from main_env.data.correspond import ObjectMotion, pixel_correspondence
from main_env.data.pairs import CrossPairs
from main_env.errors import DatasetError

WEATHER = "async_rotate_fog_000_clear"
TRAJ = "0_0__16_74"


def matrix_to_quat(r):
    """Rotation matrix -> (qx, qy, qz, qw) (Shepperd's method)."""
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return np.array([x, y, z, w])


def write_fixture(root, ep, steps=3, cams=("agent1", "agent2", "agent3")):
    """Export a recorded episode into the AirSim-MAP layout (NED poses, packed depth)."""
    for t in range(steps):
        for d, cam in enumerate(cams):
            f = ep.frame(t, d)
            for mod in ("scene", "segmentation_decoded", "depth_encoded", "pose"):
                (root / mod / WEATHER / TRAJ / cam).mkdir(parents=True, exist_ok=True)
            stem = root / "{}" / WEATHER / TRAJ / cam / f"frame{t + 100:06d}"
            cv2.imwrite(str(stem).format("scene") + ".png", f.rgb[..., ::-1])
            sem = np.repeat(f.semantic[..., None], 3, axis=-1)
            cv2.imwrite(str(stem).format("segmentation_decoded") + ".png", sem)
            cv2.imwrite(str(stem).format("depth_encoded") + ".png", encode_depth(f.depth))
            r_ned = WORLD_FROM_NED.T @ f.pose[:3, :3] @ AIRSIM_FROM_CV.T
            t_ned = WORLD_FROM_NED.T @ f.pose[:3, 3]
            values = [f.t, *t_ned, *matrix_to_quat(r_ned)]
            (root / "pose" / WEATHER / TRAJ / cam / f"frame{t + 100:06d}.txt").write_text(
                "\n".join(repr(float(v)) for v in values))
    (root / "gt_mimo_communicate.txt").write_text(
        f"(0, 1, 0) (1, 0, 2) airsim/scene/{WEATHER}/{TRAJ}/view/frame000101\n")


@pytest.fixture
def airsim_root(tmp_path, tiny):
    write_fixture(tmp_path, tiny.episodes[0])
    return tmp_path


def test_reads_frames_poses_and_depth(airsim_root, tiny):
    src = tiny.episodes[0]
    ds = AirSimMap(airsim_root)
    assert len(ds) == 1 and ds.num_drones == 3
    ep = ds.episodes[0]
    assert ep.num_steps == 3 and ep.cameras == ["agent1", "agent2", "agent3"]
    for t in range(3):
        for d in range(3):
            a, b = ep.frame(t, d), src.frame(t, d)
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.semantic, b.semantic)
            finite = np.isfinite(b.depth)
            assert np.array_equal(np.isfinite(a.depth), finite)
            assert np.allclose(a.depth[finite], b.depth[finite], rtol=1e-4)
            assert np.allclose(a.pose, b.pose, atol=1e-6)
            assert np.allclose(a.K, b.K) and a.t == pytest.approx(b.t)
    # Correspondences from the converted poses agree with the originals on static pixels.
    fa, fb = ep.frame(1, 0), ep.frame(1, 1)
    ours = pixel_correspondence(src.frame(1, 0), src.frame(1, 1), ObjectMotion.none())
    theirs = pixel_correspondence(fa, fb)
    static = ~np.isin(src.frame(1, 0).instance, src.object_ids)
    assert np.mean(ours[static] == theirs[static]) > 0.97
    assert ds.communication_labels[f"{TRAJ}/frame000101"] == ((0, 1, 0), (1, 0, 2))
    # The pair datasets take it as they take a recorded dataset.
    sample = CrossPairs(ds, "all")[0]
    assert sample["aux"].shape == (3, 128, 128)


def test_resizes_on_read(airsim_root):
    ep = AirSimMap(airsim_root, size=(64, 64)).episodes[0]
    f = ep.frame(0, 0)
    assert f.rgb.shape == (64, 64, 3) and f.depth.shape == (64, 64)
    assert f.K[0, 2] == 32


def test_depth_packing_round_trip():
    d = np.array([[0.5, 12.25, 1234.5, np.inf]], np.float32)
    back = decode_depth(encode_depth(d))
    assert np.allclose(back[:, :3], d[:, :3], rtol=1e-4) and np.isinf(back[0, 3])


def test_quaternion_convention():
    r = quat_to_matrix([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0])


def test_bad_folders(tmp_path, airsim_root):
    with pytest.raises(DatasetError, match="not an AirSim-MAP folder"):
        AirSimMap(tmp_path / "missing")
    bad = airsim_root / "pose" / WEATHER / TRAJ / "agent1" / "frame000100.txt"
    bad.write_text("1 2 3")
    with pytest.raises(DatasetError, match="bad AirSim pose file"):
        _ = AirSimMap(airsim_root).episodes[0].poses
