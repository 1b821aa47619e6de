"""Training (resumable, deterministic), evaluation and the table driver, on tiny data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from main_env import metrics
from main_env.errors import CheckpointError
from main_env.learn import table
from main_env.learn.evaluate import evaluate_checkpoint, markdown, sample_indices
from main_env.learn.train import TrainConfig, train
from main_env.models.checkpoint import load_checkpoint, read_meta


def _cfg(**kw):
    base = dict(variant="main", split="cross", iterations=4, batch_size=2, checkpoint_every=2)
    base.update(kw)
    return TrainConfig(**base)


def test_interrupted_training_resumes_to_the_same_weights(tiny, tmp_path):
    cfg = _cfg()
    train(cfg, tiny, tmp_path / "straight", progress=False)
    train(cfg, tiny, tmp_path / "parts", progress=False, max_iterations_this_run=2)
    assert read_meta(tmp_path / "parts")["iteration"] == 2
    train(cfg, tiny, tmp_path / "parts", progress=False)
    a, _ = load_checkpoint(tmp_path / "straight")
    b, meta = load_checkpoint(tmp_path / "parts")
    assert meta["iteration"] == 4
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.allclose(x.float(), y.float(), atol=1e-5), k
    with pytest.raises(CheckpointError, match="another training config"):
        train(_cfg(lr=5e-4), tiny, tmp_path / "parts", progress=False)


def test_batches_built_by_workers_train_the_same_weights(tiny, tmp_path):
    # The GPU route builds batches in DataLoader processes; the weights must not change.
    cfg = _cfg(iterations=3, checkpoint_every=3)
    train(cfg, tiny, tmp_path / "loop", progress=False)
    train(cfg, tiny, tmp_path / "workers", progress=False, workers=2)
    a, _ = load_checkpoint(tmp_path / "loop")
    b, _ = load_checkpoint(tmp_path / "workers")
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), k


def test_multiview_training_draws_its_peers_per_sample(tiny, tmp_path):
    from main_env.data.pairs import MultiViewSamples
    from main_env.errors import ConfigError

    mv = MultiViewSamples(tiny, "train", views=2, seed=3)
    a, b = mv[5], mv[5]
    assert a["aux"].shape[0] == 2 and torch.equal(a["peers"], b["peers"])
    assert int(a["index"][2]) not in a["peers"].tolist()
    assert {tuple(mv[i]["peers"].tolist()) for i in range(12)} != {(0, 1)}  # drawn, varied
    with pytest.raises(ConfigError, match="views must be between 1 and"):
        MultiViewSamples(tiny, "train", views=tiny.num_drones)
    train(_cfg(split="multiview", iterations=2), tiny, tmp_path / "mv", progress=False)
    assert read_meta(tmp_path / "mv")["train_config"]["views"] == 2


def test_evaluation_reports_the_papers_figures(tiny, tmp_path):
    train(_cfg(variant="inpainting", iterations=2), tiny, tmp_path / "inp", progress=False)
    res = evaluate_checkpoint(tmp_path / "inp", tiny, split="sequence", max_samples=6,
                              progress=False)
    assert res["samples"] == 6 and res["variant"] == "inpainting"
    for region in ("degraded_region", "full_frame"):
        s = res[region]
        assert 0 <= s["mean_iou"] <= 100 and 0 <= s["mean_accuracy"] <= 100
        assert {"building", "bus", "car", "road"} <= set(s["class_iou"])
    assert res["degraded_region"]["pixels"] < res["full_frame"]["pixels"]
    text = markdown(res)
    assert "| degraded |" in text and "building" in text


def test_sample_indices_are_spread_and_deterministic():
    idx = sample_indices(1000, 10)
    assert len(idx) == 10 and idx[0] == 0 and idx[-1] == 999
    assert np.array_equal(idx, sample_indices(1000, 10))
    assert len(sample_indices(5, 10)) == 5


def test_metrics_on_known_confusions():
    label = np.array([[1, 1, 2, 2]])
    pred = np.array([[1, 2, 2, 2]])
    conf = metrics.confusion(pred, label)
    assert conf[1, 1] == 1 and conf[1, 2] == 1 and conf[2, 2] == 2
    iou = metrics.iou_per_class(conf)
    assert iou[1] == pytest.approx(0.5) and iou[2] == pytest.approx(2 / 3)
    assert metrics.mean_iou(conf) == pytest.approx((0.5 + 2 / 3) / 2)
    assert metrics.mean_accuracy(conf) == pytest.approx((0.5 + 1.0) / 2)
    # Ignored class 0 and the mask both drop pixels.
    assert metrics.confusion(pred, np.array([[0, 1, 2, 2]])).sum() == 3
    assert metrics.confusion(pred, label, np.array([[True, False, False, False]])).sum() == 1
    per_agent = metrics.batch_confusion(np.stack([pred, label]), np.stack([label, label]))
    assert np.array_equal(per_agent[0], conf) and metrics.mean_iou(per_agent[1]) == 1.0
    assert np.isnan(metrics.mean_iou(np.zeros((11, 11))))


def test_table_runs_row_by_row_and_resumes(tiny, tmp_path, monkeypatch):
    cfg = table.TableConfig(iterations=1, eval_samples=2, batch_size=2)
    rows = [("inpainting", "sequence", "cross"), ("main", "cross", "cross")]
    doc = table.run_table(tiny.root, cfg, tmp_path / "work", tmp_path / "out",
                          progress=False, rows=rows)
    assert set(doc["rows"]) == {"inpainting/sequence", "main/cross"}
    md = (tmp_path / "out" / "table1.md").read_text()
    assert "| MAIN |" in md and "(42.8)" in md  # ours beside the paper's cross mIoU
    saved = json.loads((tmp_path / "out" / "table1.json").read_text())
    assert saved["rows"]["main/cross"]["variant"] == "main"

    def boom(*a, **k):
        raise AssertionError("a finished row was recomputed")

    monkeypatch.setattr(table, "train", boom)
    table.run_table(tiny.root, cfg, tmp_path / "work", tmp_path / "out", progress=False,
                    rows=rows)


def test_runs_from_before_a_new_config_field_still_count_as_the_same_run():
    from main_env.config import config_to_dict
    from main_env.learn.train import TrainConfig, _identity

    doc = config_to_dict(TrainConfig(iterations=3))
    old = {k: v for k, v in doc.items() if k != "corr_degraded_weight"}
    assert _identity(old) == _identity(doc)
    assert _identity(old) != _identity(config_to_dict(TrainConfig(iterations=3,
                                                                  corr_degraded_weight=4)))


def test_init_starts_from_another_checkpoint(tiny, tmp_path):
    train(_cfg(iterations=2), tiny, tmp_path / "first", progress=False)
    first = load_checkpoint(tmp_path / "first", "main", "lite")[0]
    # lr 0: the parameters stay where --init put them (only BN statistics move).
    train(_cfg(iterations=1, lr=0.0, init=str(tmp_path / "first"), min_overlap=0.2,
               teacher_forcing=0.0), tiny, tmp_path / "second", progress=False)
    second = load_checkpoint(tmp_path / "second", "main", "lite")[0]
    for (name, p), (_, q) in zip(first.named_parameters(), second.named_parameters(),
                                 strict=True):
        assert torch.equal(p, q), name
    with pytest.raises(CheckpointError):
        train(_cfg(variant="inpainting", init=str(tmp_path / "first")), tiny,
              tmp_path / "third", progress=False)


def test_qualitative_figure_scores_what_evaluation_scores(tiny, tmp_path):
    from main_env.errors import ConfigError
    from main_env.learn.figure import qualitative
    from main_env.models.checkpoint import shipped_checkpoint

    ckpts = {"Inpainting": shipped_checkpoint("inpainting"), "MAIN": shipped_checkpoint("main")}
    doc = qualitative(ckpts, tiny, tmp_path / "fig.png", split="cross", samples=1, pool=1)
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert doc["pairs"] == [0]
    for name, ckpt in ckpts.items():
        res = evaluate_checkpoint(ckpt, tiny, split="cross", max_samples=1, progress=False)
        assert doc["degraded_region_miou"][name][0] == pytest.approx(
            res["degraded_region"]["mean_iou"])
    with pytest.raises(ConfigError, match="no checkpoints"):
        qualitative({}, tiny, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
