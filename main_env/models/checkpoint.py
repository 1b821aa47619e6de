"""Checkpoints: weights in safetensors, metadata in a JSON file beside them.

``NAME.safetensors`` holds the state dict; ``NAME.json`` the variant, size, image size,
class table, dataset identity, git revision, training progress and the sha256 of the
weights file, so a torn pair (weights from one save, metadata from another) is detected.
Both are written atomically, weights first. Loading never unpickles anything.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import subprocess
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from main_env.data.schema import class_table_json
from main_env.errors import CheckpointError, ConfigError
from main_env.files import atomic_write_bytes, atomic_write_json, read_json
from main_env.models.main import LEGACY_CONFIG, MainConfig
from main_env.models.variants import build_model, get_variant

FORMAT = "main-env-checkpoint"
VERSION = 1


def paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, metadata) paths of a checkpoint named by its stem (suffix optional)."""
    p = Path(stem)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_suffix(".safetensors"), p.with_suffix(".json")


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
    weights, info = paths(stem)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu().contiguous()
        if half and v.is_floating_point():
            v = v.half()
        state[k] = v
    blob = save(state)
    atomic_write_bytes(weights, blob)
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "variant": model.variant,
        "size": model.size,
        "image_size": list(model.image_size),
        "classes": class_table_json(),
        "git_revision": git_revision(),
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "dtype": "float16" if half else "float32",
    }
    if isinstance(getattr(model, "cfg", None), MainConfig):
        doc["main_config"] = dataclasses.asdict(model.cfg)
    doc.update(meta or {})
    atomic_write_json(info, doc)
    return weights


def read_meta(stem: str | os.PathLike) -> dict:
    weights, info = paths(stem)
    if not weights.exists():
        raise CheckpointError(f"checkpoint weights {weights} do not exist")
    if not info.exists():
        raise CheckpointError(f"checkpoint metadata {info} does not exist (expected beside "
                              f"{weights.name})")
    doc = read_json(info, CheckpointError)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{info} is not a main-env checkpoint")
    if not isinstance(doc.get("version", 0), int) or doc.get("version", 0) > VERSION:
        raise CheckpointError(f"{info} has checkpoint version {doc['version']}, newer than "
                              f"this main-env reads ({VERSION})")
    return doc


def load_checkpoint(stem: str | os.PathLike, variant: str | None = None,
                    size: str | None = None) -> tuple[torch.nn.Module, dict]:
    """(model in eval mode, metadata). Rejects another variant, size or class table."""
    weights, info = paths(stem)
    doc = read_meta(stem)
    for key, want in (("variant", variant), ("size", size)):
        if want is not None and doc.get(key) != want:
            raise CheckpointError(f"checkpoint {weights} is {key} {doc.get(key)!r}, expected "
                                  f"{want!r}")
    if doc.get("classes") != class_table_json():
        raise CheckpointError(f"checkpoint {weights} was trained on another class table "
                              f"({len(doc.get('classes', []))} classes)")
    blob = weights.read_bytes()
    if hashlib.sha256(blob).hexdigest() != doc.get("weights_sha256"):
        raise CheckpointError(f"checkpoint {weights} does not match its metadata {info.name} "
                              f"(sha256 differs): a torn or edited checkpoint")
    model = build_model(doc["variant"], doc["size"], tuple(doc["image_size"]),
                        num_classes=len(doc["classes"]), main_config=_main_config(doc))
    try:
        state = load_file(str(weights))
    except Exception as e:
        raise CheckpointError(f"cannot read {weights}: {e}") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or shapes:
        layout = ""
        if isinstance(getattr(model, "cfg", None), MainConfig):
            layout = (f" built with smoother {model.cfg.smoother!r} (smooth_channels "
                      f"{model.cfg.smooth_channels}) as its metadata says")
        raise CheckpointError(f"checkpoint {weights} does not fit a {doc['size']} "
                              f"{doc['variant']}{layout}: missing {missing[:5]}, unexpected "
                              f"{unexpected[:5]}, wrong shape {shapes[:5]}")
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})
    model.eval()
    return model, doc


def _main_config(doc: dict) -> MainConfig | None:
    """The MAIN config a checkpoint was trained with (None for other variants)."""
    registered = get_variant(doc["variant"]).main_config
    if registered is None:
        return None
    # A key missing from the stored config (or the whole config, in checkpoints written
    # before it was stored) had its LEGACY_CONFIG value when the checkpoint was trained.
    stored = {**dataclasses.asdict(registered), **LEGACY_CONFIG,
              **(doc.get("main_config") or {})}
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
