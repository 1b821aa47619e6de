"""Checkpoints: weights in safetensors, metadata in a JSON file beside them.

``NAME.safetensors`` holds the state dict; ``NAME.json`` the variant, size, image size,
class table, dataset identity, git revision, training progress and the sha256 of the
weights file, so a torn pair (weights from one save, metadata from another) is detected.
Both are written atomically, weights first. Loading never unpickles anything.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
from pathlib import Path

import torch

from main_env.data.schema import class_table_json
from main_env.errors import CheckpointError, ConfigError
from main_env.files import (
    checkpoint_paths,
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)
from main_env.models.main import MainConfig
from main_env.models.variants import build_model, get_variant

FORMAT = "main-env-checkpoint"
VERSION = 1


def paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, metadata) paths of a checkpoint named by its stem (suffix optional)."""
    return checkpoint_paths(stem)


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_checkpoint(stem: str | os.PathLike, model: torch.nn.Module, meta: dict | None = None,
                    half: bool = False) -> Path:
    """Write ``model``'s weights and metadata (variant, size, image size, classes + meta).

    ``half`` stores floating-point tensors as float16 (shipped weights stay small)."""
    doc = {"variant": model.variant, "size": model.size,
           "image_size": list(model.image_size), "classes": class_table_json(),
           "git_revision": git_revision()}
    if isinstance(getattr(model, "cfg", None), MainConfig):
        doc["main_config"] = dataclasses.asdict(model.cfg)
    doc.update(meta or {})
    return save_checkpoint_files(stem, model, FORMAT, doc, VERSION, half)


def read_meta(stem: str | os.PathLike) -> dict:
    """A checkpoint's record, checked (``files.read_checkpoint_record``)."""
    return read_checkpoint_record(stem, FORMAT, "main-env checkpoint",
                                  "train one with `main-env model train`", VERSION)


def load_checkpoint(stem: str | os.PathLike, variant: str | None = None,
                    size: str | None = None) -> tuple[torch.nn.Module, dict]:
    """(model in eval mode, metadata). Rejects another variant, size or class table."""
    weights, _ = paths(stem)
    doc = read_meta(stem)
    for key, want in (("variant", variant), ("size", size)):
        if want is not None and doc.get(key) != want:
            raise CheckpointError(f"checkpoint {weights} is {key} {doc.get(key)!r}, expected "
                                  f"{want!r}")
    if doc.get("classes") != class_table_json():
        raise CheckpointError(f"checkpoint {weights} was trained on another class table "
                              f"({len(doc.get('classes', []))} classes)")
    model = build_model(doc["variant"], doc["size"], tuple(doc["image_size"]),
                        num_classes=len(doc["classes"]), main_config=_main_config(doc))
    what = f"{doc['size']} {doc['variant']}"
    if isinstance(getattr(model, "cfg", None), MainConfig):
        what += (f" built with smoother {model.cfg.smoother!r} (smooth_channels "
                 f"{model.cfg.smooth_channels})")
    return load_checkpoint_weights(stem, model, doc, what), doc


def _main_config(doc: dict) -> MainConfig | None:
    """The MAIN config a checkpoint was trained with (None for other variants)."""
    registered = get_variant(doc["variant"]).main_config
    if registered is None:
        return None
    if "main_config" not in doc:
        raise CheckpointError(f"checkpoint {doc['variant']} records no main_config (the MAIN "
                              f"options it was trained with)")
    # (an option the record lacks has the variant's default)
    stored = {**dataclasses.asdict(registered), **doc["main_config"]}
    fields = {f.name for f in dataclasses.fields(MainConfig)}
    unknown = sorted(set(stored) - fields)
    if unknown:
        raise CheckpointError(f"checkpoint {doc['variant']} has MAIN options {unknown} this "
                              f"main-env does not know (expected a subset of {sorted(fields)})")
    try:
        return MainConfig(**stored)
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"checkpoint {doc['variant']} has a bad MAIN config: {e}") from None


WEIGHTS_DIR = Path(__file__).parent / "weights"


def shipped_checkpoint(variant: str = "main", size: str = "lite") -> Path:
    """The stem of a checkpoint shipped with the package (see experiments/results/README.md)."""
    stem = WEIGHTS_DIR / f"{variant}-{size}"
    if not paths(stem)[0].exists():
        raise CheckpointError(f"no shipped {size} {variant} checkpoint at {stem}.safetensors; "
                              f"pass model=PATH or train one with `main-env model train`")
    return stem


def init_from_backbone(model: torch.nn.Module, stem: str | os.PathLike) -> dict:
    """Copy a pretrained backbone's SegNet weights (``main-env model pretrain``) into
    ``model.net`` (every variant is a SegNet plus its own parts) and return the backbone's
    metadata.

    Layers whose input widens keep the backbone's weights on the primary's channels and
    start at zero on the others, so every variant starts as the backbone on its own
    image: InputStack's first convolution (6 input channels: the auxiliary RGB's
    weights zero) and FeatureStack's first convolution after the insertion point (2K
    inputs: the auxiliary features' weights zero). Parts the backbone lacks (MAIN's
    smoothing network and temperature) keep their fresh initialisation. Refuses a
    backbone of another size, image size or class table, naming the field."""
    weights, _ = paths(stem)
    doc = read_meta(stem)
    if doc.get("variant") != "backbone":
        raise CheckpointError(f"{weights} is a {doc.get('variant')!r} checkpoint, not a "
                              f"backbone (expected one written by `main-env model pretrain`)")
    own = {"size": getattr(model, "size", None),
           "image_size": list(getattr(model, "image_size", ())),
           "num_classes": model.net.cfg.num_classes}
    theirs = {"size": doc.get("size"), "image_size": doc.get("image_size"),
              "num_classes": len(doc.get("classes", []))}
    for key in own:
        if own[key] != theirs[key]:
            raise CheckpointError(f"backbone {weights} has {key} {theirs[key]!r}, this model "
                                  f"{own[key]!r}")
    backbone, _ = load_checkpoint(stem, "backbone")
    src = backbone.net.state_dict()
    dst = model.net.state_dict()
    out = {}
    for k, t in dst.items():
        s = src[k]
        if s.shape == t.shape:
            out[k] = s.to(t.dtype)
        elif s.dim() == 4 and s.shape[0] == t.shape[0] and t.shape[1] % s.shape[1] == 0 \
                and s.shape[2:] == t.shape[2:]:
            w = torch.zeros_like(t)
            w[:, :s.shape[1]] = s
            out[k] = w
        else:
            raise CheckpointError(f"backbone {weights}: tensor {k} is {tuple(s.shape)}, the "
                                  f"{model.variant} needs {tuple(t.shape)}")
    model.net.load_state_dict(out)
    return doc
