"""The swarm-city backbone: resumable pretraining, its class weights, and every variant
starting from it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from main_env.data.schema import NUM_CLASSES
from main_env.errors import CheckpointError, ConfigError
from main_env.learn.pretrain import (
    FrameBank,
    PretrainConfig,
    evaluate_backbone,
    pretrain,
    pretrain_batch,
)
from main_env.learn.train import TrainConfig, train
from main_env.models.checkpoint import init_from_backbone, load_checkpoint, read_meta
from main_env.models.variants import build_model, class_weights


def _cfg(**kw):
    base = dict(iterations=4, batch_size=2, checkpoint_every=2)
    base.update(kw)
    return PretrainConfig(**base)


@pytest.fixture(scope="module")
def backbone(tiny, tmp_path_factory):
    stem = tmp_path_factory.mktemp("bb") / "backbone"
    pretrain(_cfg(iterations=2), tiny, stem, progress=False)
    return stem


def test_interrupted_pretraining_resumes_to_the_same_weights(tiny, tmp_path):
    bank = FrameBank(tiny, "train", progress=False)
    pretrain(_cfg(), tiny, tmp_path / "straight", progress=False, bank=bank)
    pretrain(_cfg(), tiny, tmp_path / "parts", progress=False, bank=bank,
             max_iterations_this_run=2)
    assert read_meta(tmp_path / "parts")["iteration"] == 2
    pretrain(_cfg(), tiny, tmp_path / "parts", progress=False, bank=bank)
    a, _ = load_checkpoint(tmp_path / "straight", "backbone")
    b, meta = load_checkpoint(tmp_path / "parts", "backbone")
    assert meta["iteration"] == 4
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), k
    # The frequencies the class weights came from travel with the backbone.
    freq = meta["class_frequency"]
    assert freq["unlabeled"] == 0.0 and abs(sum(freq.values()) - 1.0) < 1e-9
    with pytest.raises(CheckpointError, match="class_weighting: stored 'sqrt', asked 'none'"):
        pretrain(_cfg(class_weighting="none"), tiny, tmp_path / "parts", progress=False,
                 bank=bank)


def test_batches_are_a_function_of_seed_and_iteration(tiny):
    bank = FrameBank(tiny, "train", progress=False)
    assert len(bank) == sum(e.num_steps for e in tiny.split("train")) * tiny.num_drones
    cfg = _cfg(batch_size=6, degraded_fraction=1.0)
    x1, y1 = pretrain_batch(bank, cfg, 3)
    x2, y2 = pretrain_batch(bank, cfg, 3)
    assert torch.equal(x1, x2) and torch.equal(y1, y2)
    assert x1.dtype == torch.uint8 and x1.shape[1] == 3 and y1.dtype == torch.int64
    clean, _ = pretrain_batch(bank, _cfg(batch_size=6, degraded_fraction=0.0), 3)
    assert not torch.equal(x1, clean)  # every image of the first carries a rectangle


def test_median_frequency_balancing():
    freq = np.zeros(NUM_CLASSES)
    freq[1:5] = [0.5, 0.3, 0.15, 0.05]  # the other classes never occur
    w = class_weights(freq, "median").numpy()
    med = np.median([0.5, 0.3, 0.15, 0.05])  # 0.225
    assert np.allclose(w[1:5], med / np.array([0.5, 0.3, 0.15, 0.05]))
    assert (w[5:] == 0).all() and w[0] == 0
    assert np.allclose(class_weights(freq, "sqrt").numpy(), np.sqrt(w))
    assert np.allclose(class_weights(freq, "none").numpy()[1:5], 1.0)
    with pytest.raises(ConfigError, match="unknown class weighting"):
        class_weights(freq, "inverse")


@torch.no_grad()
def test_every_variant_starts_as_the_backbone(backbone):
    bb, _ = load_checkpoint(backbone, "backbone")
    torch.manual_seed(1)
    x = torch.randint(0, 256, (2, 3, *bb.image_size), dtype=torch.uint8)
    aux = torch.randint(0, 256, (2, 3, *bb.image_size), dtype=torch.uint8)
    want = bb(x)["logits"]
    for name in ("inpainting", "allnorm", "inputstack", "featurestack", "main", "onehot"):
        m = build_model(name, "lite", bb.image_size).eval()
        init_from_backbone(m, backbone)
        got = m(x, aux)["logits"] if name in ("inputstack", "featurestack") else m(x)["logits"]
        assert torch.allclose(got, want, atol=1e-4), name


def test_backbones_that_do_not_fit_are_refused(tiny, backbone, tmp_path):
    full = build_model("main", "full", (tiny.height, tiny.width))
    with pytest.raises(CheckpointError, match="size 'lite', this model 'full'"):
        init_from_backbone(full, backbone)
    train(TrainConfig(variant="inpainting", iterations=1, batch_size=2), tiny,
          tmp_path / "row", progress=False)
    with pytest.raises(CheckpointError, match="not a backbone"):
        init_from_backbone(build_model("main", "lite", (tiny.height, tiny.width)),
                           tmp_path / "row")
    with pytest.raises(ConfigError, match="set backbone too"):
        TrainConfig(class_weighting="median")


def test_rows_train_from_the_backbone_with_its_class_weights(tiny, backbone, tmp_path):
    # lr 0: the parameters stay where the backbone put them.
    train(TrainConfig(variant="main", split="sequence", iterations=1, batch_size=2, lr=0.0,
                      backbone=str(backbone), class_weighting="median"), tiny,
          tmp_path / "main", progress=False)
    bb, _ = load_checkpoint(backbone, "backbone")
    row, meta = load_checkpoint(tmp_path / "main", "main")
    for name, p in bb.net.named_parameters():
        assert torch.equal(p, dict(row.net.named_parameters())[name]), name
    assert meta["train_config"]["backbone"] == str(backbone)


def test_a_run_continuing_a_weighted_run_weights_its_loss_alike(tiny, backbone, tmp_path):
    import argparse

    from main_env.cli.model import _train_class_weighting

    base = dict(variant="main", split="sequence", iterations=1, batch_size=2)
    train(TrainConfig(**base, backbone=str(backbone), class_weighting="median"), tiny,
          tmp_path / "first", progress=False)
    first = read_meta(tmp_path / "first")
    assert first["class_frequency"] == read_meta(backbone)["class_frequency"]
    # Continuing it (--init) with and without the weighting trains different weights, and
    # the continuation records the frequencies for the next one.
    for w in ("median", "none"):
        train(TrainConfig(**base, init=str(tmp_path / "first"), class_weighting=w), tiny,
              tmp_path / w, progress=False)
    a = load_checkpoint(tmp_path / "median", "main")[0].state_dict()
    b = load_checkpoint(tmp_path / "none", "main")[0].state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)
    assert read_meta(tmp_path / "median")["class_frequency"] == first["class_frequency"]
    # The CLI's default: sqrt where frequencies exist, none where they do not.
    args = argparse.Namespace(class_weighting=None, backbone=None, init=str(tmp_path / "first"))
    assert _train_class_weighting(args) == "sqrt"
    train(TrainConfig(**base), tiny, tmp_path / "scratch", progress=False)
    args.init = str(tmp_path / "scratch")
    assert _train_class_weighting(args) == "none"
    with pytest.raises(ConfigError, match="records no class frequencies"):
        train(TrainConfig(**base, init=str(tmp_path / "scratch"), class_weighting="sqrt"),
              tiny, tmp_path / "refused", progress=False)


def test_backbone_evaluation_on_test_frames(tiny, backbone, tmp_path):
    bb, _ = load_checkpoint(backbone, "backbone")
    res = evaluate_backbone(bb, tiny, "test", samples=8, progress=False)
    assert res["samples"] == 8
    assert res["degraded_region"]["pixels"] < res["degraded_full"]["pixels"] == \
        res["clean"]["pixels"]
    json.dumps(res)  # a results file
