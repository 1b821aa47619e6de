"""``"pose+learned"``'s windowed smoother: MAIN's volume in a window around the warp's
prediction, its targets, the aligner ``register`` calls, its files and its training run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from main_env.errors import CheckpointError, ConfigError
from main_env.models.registration import Alignment, register
from main_env.models.window import (
    OUTSIDE,
    WindowAligner,
    WindowSmoother,
    load_window,
    offsets,
    save_window,
    targets,
    window_alignment,
    window_centres,
    window_volume,
)


def test_the_windowed_volume_is_mains_volume_read_in_the_window():
    torch.manual_seed(0)
    fa, fb = torch.randn(2, 8, 6, 6), torch.randn(2, 8, 6, 6)
    centres = torch.randint(0, 36, (2, 6, 6))
    t = torch.tensor(0.3)
    log_p, cells = window_volume(fa, fb, centres, 2, t)
    assert log_p.shape == (2, 36, 26) and cells.shape == (2, 36, 25)
    a = fa.flatten(2).transpose(1, 2)
    b = fb.flatten(2).transpose(1, 2)
    dist = torch.cdist(a, b)
    for i, n in ((0, 0), (1, 17), (0, 35)):
        c = int(centres[i].flatten()[n])
        cy, cx = divmod(c, 6)
        logits = []
        for dy, dx in offsets(2):
            y, x = cy + dy, cx + dx
            inside = 0 <= y < 6 and 0 <= x < 6
            assert int(cells[i, n, len(logits)]) == (y * 6 + x if inside else -1)
            logits.append(-dist[i, n, y * 6 + x] / t.exp() if inside else OUTSIDE)
        logits.append(-a[i, n].norm() / t.exp())
        want = torch.log_softmax(torch.tensor(logits), 0)
        assert torch.allclose(log_p[i, n], want, atol=1e-4)


def test_targets_are_window_offsets_no_match_or_ignored():
    truth = torch.tensor([[[1 * 8 + 2, 64, 7 * 8 + 7]]])  # (1, 1, 3) on an 8 x 8 sender
    centres = torch.tensor([[[0 * 8 + 3, 0, 0]]])
    got = targets(truth, centres, 2, (8, 8))
    side = 5
    assert got.tolist() == [[(1 + 2) * side + (-1 + 2), side * side, -100]]


def test_window_centres_extrapolate_the_nearest_warped_cell():
    index = np.zeros((8, 8), np.int64)
    matched = np.zeros((8, 8), bool)
    matched[1, 1], index[1, 1] = True, 2 * 8 + 2  # this region's warp moves by (+1, +1)
    centres, own = window_centres(index, matched, (8, 8))
    assert own.sum() == 1 and centres[1, 1] == 18
    assert centres[0, 0] == 1 * 8 + 1 and centres[3, 2] == 4 * 8 + 3
    assert centres[7, 7] == 7 * 8 + 7  # clipped to the sender's grid


def test_the_smoother_never_picks_outside_the_sender_and_starts_near_the_raw_volume():
    torch.manual_seed(1)
    net = WindowSmoother(radius=2, width=8).eval()
    fa, fb = torch.randn(1, 8, 8, 8), torch.randn(1, 8, 8, 8)
    centres = torch.zeros(1, 8, 8, dtype=torch.long)  # every window at the corner
    log_p, _ = window_volume(fa, fb, centres, 2, torch.tensor(0.0))
    with torch.no_grad():
        z = net(log_p, torch.zeros(1, 64, 4), (8, 8))
    outside = log_p[..., :-1] <= OUTSIDE / 2
    assert outside.any() and (z[..., :-1][outside] <= OUTSIDE / 2).all()
    inside = ~outside
    # at initialisation the smoother is the raw volume plus a faint coordinate prior
    assert (z[..., :-1][inside] - log_p[..., :-1][inside]).abs().max() < 1.0


def test_window_alignment_is_an_alignment_and_register_uses_it(tmp_path):
    torch.manual_seed(2)
    net = WindowSmoother(radius=2, width=8)
    save_window(net, tmp_path / "w", {"note": "test"})
    back = load_window(tmp_path / "w")
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k])
    fa = np.random.default_rng(0).standard_normal((8, 8, 8)).astype(np.float32)
    fb = fa.copy()  # the sender sees what the receiver sees, one cell to the right
    fb[:, :, 1:] = fa[:, :, :-1]
    first = Alignment(np.arange(64).reshape(8, 8), np.ones((8, 8), np.float32),
                      np.zeros((8, 8), np.float32))
    al = window_alignment(back, torch.tensor(-2.0), fa, fb, first, np.zeros((8, 8), bool))
    assert al.index.shape == (8, 8) and al.index.dtype == np.int64
    assert ((al.index >= 0) & (al.index <= 64)).all()
    assert np.allclose(al.score + al.nomatch, 1.0, atol=1e-5)
    with pytest.raises(CheckpointError, match="no windowed smoother"):
        load_window(tmp_path / "missing")
    aligner = WindowAligner(back, torch.tensor(-2.0))
    assert np.array_equal(aligner(fa, fb, first, np.zeros((8, 8), bool)).index, al.index)


def test_register_refuses_an_unknown_refine_and_a_missing_smoother():
    from main_env.data.schema import SensorRecord

    depth = np.full((16, 16), 10.0, np.float32)
    rec = SensorRecord(np.zeros((16, 16, 3), np.uint8), depth, np.eye(4),
                       np.array([[8.0, 0, 8], [0, 8.0, 8], [0, 0, 1]]), 0.0)
    f = np.ones((4, 4, 4), np.float32)
    with pytest.raises(ValueError, match="unknown refine"):
        register(rec, rec, "pose+learned", 4, f, f, 2, refine="bogus")
    with pytest.raises(ValueError, match="needs the windowed smoother"):
        register(rec, rec, "pose+learned", 4, f, f, 2, refine="window")


def test_refine_is_part_of_an_outcome_tables_identity(make):
    from main_env.env.outcomes import table_identity

    assert "refine" not in table_identity(make(alignment="pose+learned"))  # pnp: as before
    assert table_identity(make(alignment="pose+learned", refine="window"))["refine"] == "window"


def test_refine_is_validated_by_the_environment(make):
    with pytest.raises(ConfigError, match="refine must be one of"):
        make(alignment="pose+learned", refine="nope")
    with pytest.raises(ConfigError, match="corrects alignment='pose\\+learned'"):
        make(alignment="pose", refine="window")


def test_the_shipped_smoother_loads_and_is_small():
    from main_env.models.window import WEIGHTS

    net = load_window()
    assert isinstance(net, WindowSmoother) and not net.training and net.radius == 8
    assert WEIGHTS.with_suffix(".safetensors").stat().st_size < 20 * 2**20


@pytest.mark.slow
def test_window_training_resumes_where_it_stopped(tiny_root, tmp_path):
    from main_env.learn.window import WindowTrainConfig, train_window

    cfg = WindowTrainConfig(iterations=2, batch_size=2, checkpoint_every=1, val_pairs=2,
                            val_noise=(1.0,), min_overlap=0.0, radius=2, width=8)
    whole = train_window(cfg, tiny_root, tiny_root, tmp_path / "a", progress=False)
    assert set(whole) == {"1"} and {"warp", "raw", "smoothed"} <= set(whole["1"]["clean"])
    # the same run stopped after its first iteration and resumed: the same weights
    train_window(cfg, tiny_root, tiny_root, tmp_path / "b", progress=False, minutes=0)
    train_window(cfg, tiny_root, tiny_root, tmp_path / "b", progress=False)
    a, b = load_window(tmp_path / "a" / "window-lite"), load_window(tmp_path / "b" / "window-lite")
    for k, v in a.state_dict().items():
        assert torch.allclose(v, b.state_dict()[k], atol=1e-6), k
    with pytest.raises(ConfigError, match="another config"):
        train_window(WindowTrainConfig(iterations=3, batch_size=2, val_pairs=2,
                                       val_noise=(1.0,), radius=2, width=8),
                     tiny_root, tiny_root, tmp_path / "a", progress=False)
