"""Degradations: seeded, confined to their mask, every kind."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from main_env.data.degrade import KINDS, DegradationConfig, Rect, apply, degrade, sample_rect
from main_env.errors import ConfigError


@pytest.fixture
def image():
    rng = np.random.default_rng(0)
    base = rng.integers(60, 200, (128, 128, 3), dtype=np.uint8)
    return base


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_changes_only_its_region_and_is_reproducible(image, kind):
    cfg = DegradationConfig(kind=kind)
    out, mask = degrade(image, np.random.default_rng(4), cfg)
    again, mask2 = degrade(image, np.random.default_rng(4), cfg)
    assert out.dtype == np.uint8 and out.shape == image.shape and mask.dtype == bool
    assert np.array_equal(out, again) and np.array_equal(mask, mask2)
    assert np.array_equal(out[~mask], image[~mask])
    changed = np.any(out != image, axis=-1)
    assert changed[mask].mean() > 0.5
    other, _ = degrade(image, np.random.default_rng(5), cfg)
    assert not np.array_equal(other, out)


def test_noise_is_uniform(image):
    out, mask = apply(image, Rect(0, 0, 128, 128), DegradationConfig(),
                      np.random.default_rng(1))
    v = out[mask].astype(float)
    assert abs(v.mean() - 127.5) < 2 and v.min() == 0 and v.max() == 255


def test_input_is_not_modified(image):
    before = image.copy()
    degrade(image, np.random.default_rng(0), DegradationConfig(kind="blackout"))
    assert np.array_equal(image, before)


@settings(max_examples=40, deadline=None)
@given(lo=st.floats(0.05, 1.0), span=st.floats(0.0, 1.0), seed=st.integers(0, 2**31),
       h=st.sampled_from([64, 96, 128]), w=st.sampled_from([64, 128]))
def test_rectangles_respect_the_size_range(lo, span, seed, h, w):
    hi = min(1.0, lo + span)
    cfg = DegradationConfig(size=(lo, hi))
    r = sample_rect(np.random.default_rng(seed), h, w, cfg)
    assert 0 <= r.y0 < r.y1 <= h and 0 <= r.x0 < r.x1 <= w
    assert round(lo * h) - 1 <= r.y1 - r.y0 <= round(hi * h) + 1
    assert round(lo * w) - 1 <= r.x1 - r.x0 <= round(hi * w) + 1


def test_bad_configs_and_inputs():
    with pytest.raises(ConfigError, match="unknown degradation kind 'rain'"):
        DegradationConfig(kind="rain")
    with pytest.raises(ConfigError, match="size"):
        DegradationConfig(size=(0.6, 0.3))
    with pytest.raises(ValueError, match=r"uint8 \(H, W, 3\)"):
        degrade(np.zeros((8, 8), np.uint8), np.random.default_rng(0))
    r = Rect(10, 10, 20, 20).shifted(200, -50, 64, 64)
    assert (r.y1, r.x0) == (64, 0)


def test_a_smudge_is_a_translucent_film_of_bounded_opacity():
    from main_env.data.degrade import SMUDGE_COLOUR, SMUDGE_OPACITY

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    cfg = DegradationConfig(kind="smudge")
    out, mask = apply(img, Rect(10, 10, 50, 40), cfg, np.random.default_rng(1))
    assert (out[~mask] == img[~mask]).all()
    # inside, each pixel lies between the softened scene and the film colour: its share
    # of the colour stays within the opacity range (the scene still shows through)
    diff = np.abs(out[mask].astype(float) - img[mask].astype(float)).mean()
    flat = np.full_like(img, 200)
    got, _ = apply(flat, Rect(10, 10, 50, 40), cfg, np.random.default_rng(1))
    share = (200.0 - got[mask].astype(float)) / (200.0 - np.array(SMUDGE_COLOUR))
    lo, hi = SMUDGE_OPACITY
    assert share.min() >= 0.7 * lo - 0.02 and share.max() <= hi + 0.02
    assert 5 < diff < 120  # changed, not erased


def test_a_tuple_of_kinds_draws_one_per_rectangle():
    cfg = DegradationConfig(kind=("blur", "smudge"))
    assert cfg.kinds == ("blur", "smudge") and cfg.of_kind("blur").kind == "blur"
    img = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    with pytest.raises(ConfigError, match="one degradation kind"):
        apply(img, Rect(0, 0, 8, 8), cfg, np.random.default_rng(0))
    degrade(img, np.random.default_rng(0), cfg)  # draws a kind, then applies it
    for bad in (("noise", "noise"), ("noise", "rain"), ()):
        with pytest.raises(ConfigError, match="unknown degradation kind"):
            DegradationConfig(kind=bad)
