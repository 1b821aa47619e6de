"""Confusion-matrix segmentation metrics: the one place IoU and accuracy are computed.

Conventions follow the paper and the AirSim-MAP literature: class 0 (unlabeled) is
ignored; "mean accuracy" is the mean over classes of per-class pixel accuracy (recall);
"mean IoU" is the mean over classes that occur (in the labels or the predictions) of
intersection over union. Metrics can be restricted to a region (the degraded rectangle).
"""

from __future__ import annotations

import warnings

import numpy as np

from main_env.data.schema import CLASS_NAMES, NUM_CLASSES

IGNORE = 0


def confusion(pred: np.ndarray, label: np.ndarray, mask: np.ndarray | None = None,
              num_classes: int = NUM_CLASSES) -> np.ndarray:
    """int64 (C, C) counts, rows = label, columns = prediction, over pixels where ``mask``
    is true and the label is not ignored. Any leading batch shape is allowed."""
    pred = np.asarray(pred).astype(np.int64).ravel()
    label = np.asarray(label).astype(np.int64).ravel()
    if pred.shape != label.shape:
        raise ValueError(f"pred and label differ in size: {pred.shape} vs {label.shape}")
    keep = (label != IGNORE) & (label >= 0) & (label < num_classes)
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool).ravel()
    idx = label[keep] * num_classes + np.clip(pred[keep], 0, num_classes - 1)
    return np.bincount(idx, minlength=num_classes * num_classes).reshape(num_classes,
                                                                         num_classes)


def batch_confusion(pred: np.ndarray, label: np.ndarray, mask: np.ndarray | None = None,
                    num_classes: int = NUM_CLASSES) -> np.ndarray:
    """int64 (B, C, C): one confusion matrix per leading index (e.g. per agent)."""
    pred = np.asarray(pred)
    label = np.asarray(label)
    b = pred.shape[0]
    pred = pred.reshape(b, -1).astype(np.int64)
    label = label.reshape(b, -1).astype(np.int64)
    keep = (label != IGNORE) & (label >= 0) & (label < num_classes)
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool).reshape(b, -1)
    rows = np.broadcast_to(np.arange(b)[:, None], keep.shape)[keep]
    idx = (rows * num_classes + label[keep]) * num_classes + np.clip(pred[keep], 0,
                                                                     num_classes - 1)
    return np.bincount(idx, minlength=b * num_classes * num_classes).reshape(
        b, num_classes, num_classes)


def iou_per_class(conf: np.ndarray) -> np.ndarray:
    """float64 (..., C): IoU per class, nan where the class never occurs."""
    conf = np.asarray(conf, dtype=np.float64)
    tp = np.diagonal(conf, axis1=-2, axis2=-1)
    return _ratio(tp, conf.sum(-1) + conf.sum(-2) - tp)


def mean_iou(conf: np.ndarray) -> np.ndarray:
    """Mean IoU over the classes that occur (ignored class excluded); nan if none."""
    return _nanmean(iou_per_class(conf)[..., 1:])


def accuracy_per_class(conf: np.ndarray) -> np.ndarray:
    """float64 (..., C): per-class pixel accuracy (recall), nan where a class is absent."""
    conf = np.asarray(conf, dtype=np.float64)
    return _ratio(np.diagonal(conf, axis1=-2, axis2=-1), conf.sum(-1))


def mean_accuracy(conf: np.ndarray) -> np.ndarray:
    return _nanmean(accuracy_per_class(conf)[..., 1:])


def pixel_accuracy(conf: np.ndarray) -> np.ndarray:
    conf = np.asarray(conf, dtype=np.float64)
    return _ratio(np.diagonal(conf, axis1=-2, axis2=-1).sum(-1), conf.sum((-1, -2)))


def summary(conf: np.ndarray) -> dict:
    """The paper's figures from one confusion matrix (percent)."""
    iou = iou_per_class(conf)
    return {
        "mean_accuracy": 100 * float(mean_accuracy(conf)),
        "mean_iou": 100 * float(mean_iou(conf)),
        "pixel_accuracy": 100 * float(pixel_accuracy(conf)),
        "class_iou": {CLASS_NAMES[c]: (None if np.isnan(iou[c]) else 100 * float(iou[c]))
                      for c in range(1, len(iou))},
        "pixels": int(np.asarray(conf).sum()),
    }


def _nanmean(x: np.ndarray) -> np.ndarray:
    """Mean over the last axis ignoring nan; an all-nan slice gives nan without a warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=-1)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, nan where den == 0 (no warning)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1), np.nan)
