"""The paper's Figure 1, on our data: degraded primary, auxiliary, truth and model outputs.

Samples are taken evenly from the same evaluation pairs (and degradations) that
``model eval`` scores, not picked by how well any model does on them; each model's panel
carries its mIoU inside that sample's degraded rectangle.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from main_env import metrics
from main_env.data.schema import colorize
from main_env.data.store import Dataset
from main_env.errors import ConfigError
from main_env.files import atomic_write_bytes
from main_env.learn.evaluate import EVAL_SEED, degradation_of, sample_indices
from main_env.learn.train import make_pairs, model_inputs
from main_env.models.checkpoint import load_checkpoint


def _outline(img: np.ndarray, mask: np.ndarray, color=(255, 255, 0)) -> np.ndarray:
    """``img`` with the border of ``mask`` drawn in ``color``."""
    m = mask.astype(bool)
    inner = m.copy()
    inner[1:-1, 1:-1] = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    out = img.copy()
    out[m & ~inner] = color
    return out


@torch.no_grad()
def qualitative(ckpts: dict[str, str | os.PathLike], data: str | os.PathLike | Dataset,
                out: str | os.PathLike, split: str = "cross", samples: int = 4,
                min_overlap: float = 0.0, pool: int = 1000) -> dict:
    """Draw ``samples`` rows (evenly spread over the first ``pool`` evaluation pairs) and
    one column per model in ``ckpts`` (title -> checkpoint); write a PNG to ``out``.

    Returns the per-sample, per-model degraded-region mIoU drawn in the titles."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not ckpts:
        raise ConfigError("qualitative figure: no checkpoints given; expected name=CKPT pairs")
    if samples < 1:
        raise ConfigError(f"qualitative figure: samples must be >= 1, got {samples}")
    ds = data if isinstance(data, Dataset) else Dataset(data)
    models = {name: load_checkpoint(path) for name, path in ckpts.items()}
    degs = {name: degradation_of(meta) for name, (_, meta) in models.items()}
    first = next(iter(degs.values()))
    if any(d != first for d in degs.values()):
        raise ConfigError("qualitative figure: the checkpoints were trained with different "
                          "degradations; expected one degradation so the panels match")
    pairs = make_pairs(ds, split, "test", EVAL_SEED, first, min_overlap=min_overlap)
    eval_idx = sample_indices(len(pairs), pool)
    picks = eval_idx[sample_indices(len(eval_idx), samples)]
    batch = default_collate([pairs[int(i)] for i in picks])
    label = batch["label"].numpy()
    mask = batch["mask"].numpy()
    preds, scores = {}, {}
    for name, (model, _) in models.items():
        model.eval()
        primary, aux = model_inputs(model.variant, batch)
        preds[name] = model(primary, aux)["logits"].argmax(1).numpy()
        conf = metrics.batch_confusion(preds[name], label, mask)
        scores[name] = [100 * float(v) for v in metrics.mean_iou(conf)]

    cols = ["primary (degraded)", "auxiliary", "ground truth", *models]
    fig, axes = plt.subplots(len(picks), len(cols), figsize=(2.1 * len(cols), 2.2 * len(picks)),
                             squeeze=False)
    for r in range(len(picks)):
        panels = [_outline(batch["primary"][r].permute(1, 2, 0).numpy(), mask[r]),
                  batch["aux"][r].permute(1, 2, 0).numpy(),
                  _outline(colorize(label[r].astype(np.uint8)), mask[r])]
        panels += [_outline(colorize(preds[n][r].astype(np.uint8)), mask[r]) for n in models]
        for c, (ax, img) in enumerate(zip(axes[r], panels, strict=True)):
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            title = cols[c]
            if c >= 3:
                title = f"{title}\n{scores[cols[c]][r]:.1f} mIoU in box"
            if r == 0 or c >= 3:
                ax.set_title(title, fontsize=8)
    fig.suptitle(f"{split} split, test episodes; yellow box: degraded region", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, buf.getvalue())
    return {"split": split, "min_overlap": min_overlap,
            "pairs": [int(i) for i in picks],
            "index": batch["index"].tolist(), "degraded_region_miou": scores}
