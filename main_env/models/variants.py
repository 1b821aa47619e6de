"""The paper's baselines and the variant registry (one name -> one class and config).

Baselines (all SegNet-based, as in the paper): Inpainting (the degraded primary only; also
the lower bound), AllNorm (the clean primary only; the upper bound), InputStack (primary
and auxiliary RGB stacked as a 6-channel input), FeatureStack (features concatenated
after the second block), ViewPooling (element-wise max over the views' features, MVCNN
style). MAIN and its ablations live in models/main.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from main_env.data.schema import NUM_CLASSES
from main_env.errors import ConfigError
from main_env.models.main import MAIN, MainConfig
from main_env.models.segnet import STRIDE, BackboneConfig, SegNet, check_inputs, normalize


def _no_corr(logits: torch.Tensor) -> dict:
    return {"logits": logits, "corr_logits": None, "source": None}


class SingleView(nn.Module):
    """A plain SegNet on one image (Inpainting on the degraded primary, AllNorm on the
    clean one: which image it gets is the registry's ``input``)."""

    def __init__(self, backbone: BackboneConfig) -> None:
        super().__init__()
        self.net = SegNet(backbone)

    def encode(self, image: torch.Tensor):
        return self.net.encode(normalize(image))

    def decode(self, f: torch.Tensor, skips) -> torch.Tensor:
        return self.net.decode(f, skips)

    def forward(self, primary: torch.Tensor, aux: torch.Tensor | None = None) -> dict:
        check_inputs(self, primary, None)
        return _no_corr(self.net(normalize(primary)))


def _single_aux(aux: torch.Tensor | None, name: str) -> torch.Tensor:
    if aux is None:
        raise ValueError(f"{name} needs an auxiliary image")
    if aux.dim() == 5:
        if aux.shape[1] != 1:
            raise ValueError(f"{name} takes exactly one auxiliary view, got {aux.shape[1]}")
        aux = aux[:, 0]
    return aux


class InputStack(nn.Module):
    def __init__(self, backbone: BackboneConfig) -> None:
        super().__init__()
        self.net = SegNet(BackboneConfig(backbone.size, backbone.num_classes, in_channels=6))

    def forward(self, primary, aux=None) -> dict:
        check_inputs(self, primary, aux)
        aux = _single_aux(aux, "InputStack")
        return _no_corr(self.net(normalize(torch.cat([primary, aux], 1))))


class FeatureStack(nn.Module):
    def __init__(self, backbone: BackboneConfig) -> None:
        super().__init__()
        self.net = SegNet(BackboneConfig(backbone.size, backbone.num_classes,
                                         feature_multiplier=2))

    def forward(self, primary, aux=None) -> dict:
        check_inputs(self, primary, aux)
        aux = _single_aux(aux, "FeatureStack")
        fa, skips = self.net.encode(normalize(primary))
        fb, _ = self.net.encode(normalize(aux))
        return _no_corr(self.net.decode(torch.cat([fa, fb], 1), skips))


class ViewPooling(nn.Module):
    def __init__(self, backbone: BackboneConfig) -> None:
        super().__init__()
        self.net = SegNet(backbone)

    def forward(self, primary, aux=None) -> dict:
        check_inputs(self, primary, aux)
        fa, skips = self.net.encode(normalize(primary))
        if aux is None or aux.numel() == 0:
            return _no_corr(self.net.decode(fa, skips))
        if aux.dim() == 4:
            aux = aux[:, None]
        b, v = aux.shape[:2]
        fb, _ = self.net.encode(normalize(aux.flatten(0, 1)))
        pooled = torch.maximum(fa, fb.view(b, v, *fb.shape[1:]).amax(1))
        return _no_corr(self.net.decode(pooled, skips))


@dataclass(frozen=True)
class Variant:
    """A registry entry: how to build the model and what it is fed."""

    name: str
    paper_name: str
    build: Callable[[BackboneConfig, tuple[int, int]], nn.Module]
    input: str = "degraded"  # which primary image: "degraded" or "clean"
    uses_aux: bool = True
    main_config: MainConfig | None = None


def _main(cfg: MainConfig):
    return lambda backbone, grid: MAIN(backbone, cfg, grid)


VARIANTS: dict[str, Variant] = {v.name: v for v in [
    Variant("backbone", "Swarm-city backbone (pretrained SegNet)", lambda b, g: SingleView(b),
            uses_aux=False),
    Variant("inpainting", "Inpainting", lambda b, g: SingleView(b), uses_aux=False),
    Variant("allnorm", "AllNorm (clean input, upper bound)", lambda b, g: SingleView(b),
            input="clean", uses_aux=False),
    Variant("inputstack", "InputStack", lambda b, g: InputStack(b)),
    Variant("featurestack", "FeatureStack", lambda b, g: FeatureStack(b)),
    Variant("viewpooling", "ViewPooling", lambda b, g: ViewPooling(b)),
    Variant("nosimloss", "NoSimLoss", _main(MainConfig(sim_loss=False)),
            main_config=MainConfig(sim_loss=False)),
    Variant("nosmoothing", "NoSmoothing", _main(MainConfig(smoothing=False)),
            main_config=MainConfig(smoothing=False)),
    Variant("onehot", "OneHot", _main(MainConfig(one_hot=True)),
            main_config=MainConfig(one_hot=True)),
    Variant("main", "MAIN", _main(MainConfig()), main_config=MainConfig()),
]}


def get_variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise ConfigError(f"unknown model variant {name!r}; expected one of {sorted(VARIANTS)}")
    return VARIANTS[name]


def build_model(variant: str, size: str = "lite", image_size: tuple[int, int] = (128, 128),
                num_classes: int = NUM_CLASSES,
                main_config: MainConfig | None = None) -> nn.Module:
    """The model of ``variant`` for images of ``image_size`` (a multiple of the stride).

    ``main_config`` replaces a MAIN variant's registered config (a checkpoint's own)."""
    v = get_variant(variant)
    if main_config is not None:
        if v.main_config is None:
            raise ConfigError(f"variant {variant!r} is not a MAIN variant; it takes no "
                              f"MAIN config")
        v = Variant(v.name, v.paper_name, _main(main_config), v.input, v.uses_aux,
                    main_config)
    h, w = image_size
    if h % STRIDE or w % STRIDE or h < 32 or w < 32:
        raise ConfigError(f"image size {image_size} must be at least 32 and a multiple of "
                          f"{STRIDE}")
    backbone = BackboneConfig(size=size, num_classes=num_classes)
    model = v.build(backbone, (h // STRIDE, w // STRIDE))
    model.variant = v.name
    model.size = size
    model.image_size = (h, w)
    return model


WEIGHTINGS = ("none", "median", "sqrt")


def class_weights(freq: np.ndarray | list, weighting: str) -> torch.Tensor:
    """float32 (NUM_CLASSES,) loss weights from class frequencies (absent classes and
    unlabeled get 0: they never occur in a target, or are ignored)."""
    freq = np.asarray(freq, dtype=np.float64)
    if weighting not in WEIGHTINGS:
        raise ConfigError(f"unknown class weighting {weighting!r}; expected one of "
                          f"{WEIGHTINGS}")
    present = freq > 0
    w = np.zeros_like(freq)
    if weighting == "none":
        w[present] = 1.0
    else:
        med = np.median(freq[present])
        w[present] = med / freq[present]
        if weighting == "sqrt":
            w = np.sqrt(w)
    return torch.tensor(w, dtype=torch.float32)


def compute_loss(model: nn.Module, out: dict, label: torch.Tensor,
                 corr: torch.Tensor | None, seg_weight: float = 1.0,
                 corr_weight: float = 1.0,
                 corr_cell_weight: torch.Tensor | None = None,
                 class_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Cross-entropy for segmentation (class 0, unlabeled, ignored) plus, for MAIN variants
    that train it, cross-entropy of the correspondence logits against ``corr`` (B, Hs, Ws)
    or (B, V, Hs, Ws), NO_MATCH included as a class; ``corr_cell_weight`` (B, Hs, Ws)
    weights each primary cell's term (a weighted mean); ``class_weight`` (classes,) weights
    the segmentation loss per class."""
    seg = F.cross_entropy(out["logits"], label, weight=class_weight, ignore_index=0)
    parts = {"seg": float(seg.detach())}
    total = seg_weight * seg
    cfg = getattr(model, "cfg", None)
    if isinstance(cfg, MainConfig) and cfg.sim_loss and out.get("corr_logits") is not None:
        logits = out["corr_logits"]  # (B, V, M+1, Hs, Ws)
        target = corr if corr.dim() == 4 else corr[:, None]
        if corr_cell_weight is None:
            c = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1))
        else:
            each = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1),
                                   reduction="none").unflatten(0, target.shape[:2])
            w = corr_cell_weight[:, None].expand_as(each)
            c = (each * w).sum() / w.sum()
        parts["corr"] = float(c.detach())
        total = total + corr_weight * c
    return total, parts
