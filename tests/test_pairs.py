"""Sequence / Cross / multi-view samples, and the split by unseen cities."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from main_env.data.correspond import correspond
from main_env.data.degrade import DegradationConfig
from main_env.data.pairs import CrossPairs, MultiViewSamples, SequencePairs
from main_env.errors import ConfigError


def test_sequence_pairs(tiny):
    ds = SequencePairs(tiny, "train", k=1, seed=0)
    eps = tiny.split("train")
    assert len(ds) == sum(e.num_drones * (e.num_steps - 1) for e in eps)
    s = ds[5]
    e, t, d, ta = s["index"].tolist()
    assert ta == t - 1
    assert s["primary"].dtype == torch.uint8 and s["primary"].shape == (3, 128, 128)
    assert s["label"].dtype == torch.int64 and s["mask"].dtype == torch.bool
    frame = eps[e].frame(t, d)
    aux = eps[e].frame(t - 1, d)
    assert np.array_equal(s["primary_clean"].permute(1, 2, 0).numpy(), frame.rgb)
    assert np.array_equal(s["aux"].permute(1, 2, 0).numpy(), aux.rgb)
    assert np.array_equal(s["label"].numpy(), frame.semantic)
    assert np.array_equal(s["corr"].numpy(), correspond(eps[e], (t, d), (t - 1, d)))
    # Degraded only inside the mask, and the same sample every time it is read.
    m = s["mask"].numpy()
    p = s["primary"].permute(1, 2, 0).numpy()
    assert np.array_equal(p[~m], frame.rgb[~m]) and m.any()
    assert torch.equal(ds[5]["primary"], s["primary"])
    other = SequencePairs(tiny, "train", seed=1)[5]
    assert not torch.equal(other["mask"], s["mask"]) or not torch.equal(other["primary"],
                                                                         s["primary"])


def test_cross_pairs_cover_every_ordered_pair(tiny):
    ds = CrossPairs(tiny, "test", degradation=DegradationConfig(kind="blur"))
    eps = tiny.split("test")
    n = eps[0].num_drones
    assert len(ds) == sum(e.num_steps for e in eps) * n * (n - 1)
    pairs = {(t, a, b) for (_, t, a, b) in ds.items}
    assert (0, 0, 5) in pairs and (0, 5, 0) in pairs and (0, 2, 2) not in pairs
    s = ds[len(ds) - 1]
    assert s["corr"].shape == (32, 32)
    assert int(s["corr"].min()) >= 0 and int(s["corr"].max()) <= 1024


def test_multiview_samples(tiny):
    ds = MultiViewSamples(tiny, "val")
    s = ds[3]
    assert s["aux"].shape == (5, 3, 128, 128) and s["corr"].shape == (5, 32, 32)
    assert s["aux_label"].shape == (5, 128, 128)
    a = s["index"][2].item()
    assert a not in s["peers"].tolist() and len(set(s["peers"].tolist())) == 5
    loader = torch.utils.data.DataLoader(ds, batch_size=4)
    batch = next(iter(loader))
    assert batch["aux"].shape == (4, 5, 3, 128, 128)


def test_test_split_uses_unseen_cities(tiny):
    train = {e.city for e in tiny.split("train")}
    held = {e.city for e in tiny.split("val") + tiny.split("test")}
    assert train and held and not train & held


def test_pair_errors(tiny):
    with pytest.raises(ConfigError, match="k must be at least 1"):
        SequencePairs(tiny, "train", k=0)
    with pytest.raises(ConfigError, match="stride 5"):
        CrossPairs(tiny, "train", stride=5)
    with pytest.raises(IndexError):
        CrossPairs(tiny, "val")[10**6]


def test_cross_pairs_filtered_by_overlap(tiny, tmp_path):
    from main_env.data.correspond import episode_motion, pixel_correspondence, view_overlap

    every = CrossPairs(tiny, "train")
    some = CrossPairs(str(tiny.root), "train", min_overlap=0.4)  # a path works too
    assert 0 < len(some) < len(every) and set(some.items) <= set(every.items)
    # The estimate on every 4th pixel tracks the exact pixel-level overlap.
    for e, t, a, b in every.items[::7]:
        fa, fb = every._frame(e, t, a), every._frame(e, t, b)
        motion = episode_motion(every.episodes[e], t, t)
        exact = np.mean(pixel_correspondence(fa, fb, motion) != 128 * 128)
        assert abs(view_overlap(fa, fb, motion) - exact) < 0.05
        assert ((e, t, a, b) in some.items) == (view_overlap(fa, fb, motion) >= 0.4)
    with pytest.raises(ConfigError, match="min_overlap"):
        CrossPairs(tiny, "train", min_overlap=1.5)
    with pytest.raises(ConfigError, match="lower min_overlap"):
        CrossPairs(tiny, "train", min_overlap=1.0)


def test_a_turned_auxiliary_view_keeps_its_correspondences(tiny):
    from main_env.data.correspond import pixel_correspondence
    from main_env.data.pairs import rotate_view

    ep = tiny.split("train")[0]
    a, b = ep.frame(3, 0), ep.frame(2, 0)
    pix = pixel_correspondence(a, b)
    same = rotate_view(b.rgb, b.semantic, pix, 0.0)
    assert np.array_equal(same[1], b.semantic) and np.array_equal(same[2], pix)
    nm = pix.size
    ok = pix != nm

    def agree(sem, corr):  # A's label equals the label at its match in B
        hit = corr != nm
        return float(np.mean(a.semantic[hit] == sem.ravel()[corr[hit]])), hit.sum()

    base, _ = agree(b.semantic, pix)
    for angle in (35.0, -120.0):
        rgb, sem, corr = rotate_view(b.rgb, b.semantic, pix, angle)
        assert rgb.shape == b.rgb.shape and rgb.dtype == np.uint8
        rate, kept = agree(sem, corr)
        assert rate > base - 0.02, (angle, rate, base)  # the matches turned with the view
        assert 0 < kept < ok.sum()  # some matches leave the turned image
        assert not np.array_equal(sem, b.semantic)
    # In training samples: a per-sample angle, the same whenever the sample is read, and
    # the cell correspondences of the turned view.
    plain = SequencePairs(tiny, "train", seed=0)
    turned = SequencePairs(tiny, "train", seed=0, aux_rotation=90.0)
    s, r = plain[4], turned[4]
    assert torch.equal(s["primary"], r["primary"]) and not torch.equal(s["aux"], r["aux"])
    assert torch.equal(turned[4]["aux"], r["aux"]) and torch.equal(turned[4]["corr"], r["corr"])
    assert not torch.equal(s["corr"], r["corr"])
    with pytest.raises(ConfigError, match="aux_rotation"):
        SequencePairs(tiny, "train", aux_rotation=200.0)
