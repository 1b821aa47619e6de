"""The SegNet backbone (VGG16-bn encoder layout), split at the insertion point.

``encode(image)`` runs the first two VGG blocks (4 conv layers, 2 poolings) on a drone and
gives the feature map ``f`` (K channels, stride 4) that drones exchange, plus the pooling
indices the drone keeps for its own decoder. ``decode(f, skips)`` runs the remaining
three VGG blocks (9 conv layers, 3 poolings) and the SegNet decoder, which unpools with
the saved indices at all five stages. ``full`` has the paper's widths (K = 128); ``lite``
scales every width by 0.25 (K = 32) so that it trains on two CPU cores.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from main_env.data.schema import NUM_CLASSES
from main_env.errors import CheckpointError, ConfigError

#: VGG16 conv widths per block; the insertion point is after block 2.
VGG16_BLOCKS: tuple[tuple[int, ...], ...] = ((64, 64), (128, 128), (256, 256, 256),
                                              (512, 512, 512), (512, 512, 512))
SPLIT_BLOCK = 2
SIZES = {"full": 1.0, "lite": 0.25}
STRIDE = 2 ** SPLIT_BLOCK

# ImageNet statistics, as torchvision's VGG weights expect.
_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


@dataclass(frozen=True)
class BackboneConfig:
    size: str = "lite"
    num_classes: int = NUM_CLASSES
    in_channels: int = 3  # 6 for InputStack
    feature_multiplier: int = 1  # decode input is multiplier * K channels (FeatureStack: 2)

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise ConfigError(f"unknown model size {self.size!r}; expected one of {sorted(SIZES)}")

    @property
    def widths(self) -> tuple[tuple[int, ...], ...]:
        m = SIZES[self.size]
        return tuple(tuple(max(4, int(round(c * m))) for c in block) for block in VGG16_BLOCKS)

    @property
    def feature_channels(self) -> int:
        """K: the channels of the exchanged feature map."""
        return self.widths[SPLIT_BLOCK - 1][-1]


def check_images(image, name: str = "image", channels: int = 3,
                 size: tuple[int, int] | None = None) -> torch.Tensor:
    """Validate a batch of images at a model's boundary: uint8 (B, channels, H, W), and
    (H, W) == size when given. Raises ValueError naming what was wrong."""
    if not isinstance(image, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(image).__name__}")
    if image.dtype != torch.uint8:
        raise ValueError(f"{name} must be uint8 (B, {channels}, H, W) in 0..255, got "
                         f"{image.dtype} (float images and NaNs are not accepted)")
    if image.dim() != 4 or image.shape[1] != channels:
        raise ValueError(f"{name} must have shape (B, {channels}, H, W), got "
                         f"{tuple(image.shape)}")
    if size is not None and tuple(image.shape[-2:]) != tuple(size):
        raise ValueError(f"{name} is {image.shape[-2]}x{image.shape[-1]}, this model was "
                         f"built for {size[0]}x{size[1]}")
    return image


def check_inputs(model: nn.Module, primary: torch.Tensor, aux: torch.Tensor | None) -> None:
    """Validate a variant's inputs: primary uint8 (B, 3, H, W); aux None, empty, uint8
    (B, 3, H, W) or (B, V, 3, H, W); (H, W) the model's image size."""
    size = getattr(model, "image_size", None)
    check_images(primary, "primary", 3, size)
    if aux is None or aux.numel() == 0:
        return
    if aux.dim() not in (4, 5):
        raise ValueError(f"aux must be (B, 3, H, W) or (B, V, 3, H, W), got {tuple(aux.shape)}")
    views = aux if aux.dim() == 5 else aux[:, None]
    if views.shape[0] != primary.shape[0]:
        raise ValueError(f"aux has batch size {views.shape[0]}, primary {primary.shape[0]}")
    check_images(views.flatten(0, 1), "aux", 3, size)


def class_ids(logits: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W) class ids of logits (B, C, H, W): per pixel the first class of
    largest logit, as ``argmax(1)``, which on CPU reduces across channels about 8x slower
    (measured: 64 x 13 x 128 x 128 logits, 0.20 s against 0.026 s)."""
    return logits.max(1).indices.to(torch.uint8)


def normalize(image: torch.Tensor) -> torch.Tensor:
    """uint8 (B, C, H, W) with C a multiple of 3 -> float32 normalised as for VGG."""
    x = image.float() / 255.0
    c = x.shape[1]
    mean = _MEAN.to(x.device).repeat(1, c // 3, 1, 1)
    std = _STD.to(x.device).repeat(1, c // 3, 1, 1)
    return (x - mean) / std


def _conv_bn(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class SegNet(nn.Module):
    """SegNet with a VGG16-bn encoder; the building block of every variant."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.cfg = cfg
        widths = cfg.widths
        self.enc = nn.ModuleList()
        cin = cfg.in_channels
        for b, block in enumerate(widths):
            layers = []
            if b == SPLIT_BLOCK:
                cin = cin * cfg.feature_multiplier
            for c in block:
                layers.append(_conv_bn(cin, c))
                cin = c
            self.enc.append(nn.Sequential(*layers))
        # Decoder stage s mirrors encoder block s: its convs map back to the width of the
        # block before it (the last stage ends in the classifier).
        self.dec = nn.ModuleList()
        for b in reversed(range(len(widths))):
            block = widths[b]
            out = widths[b - 1][-1] if b > 0 else block[0]
            layers = [_conv_bn(block[-1], block[-1]) for _ in range(len(block) - 1)]
            layers.append(_conv_bn(block[-1], out))
            self.dec.append(nn.Sequential(*layers))
        self.classifier = nn.Conv2d(widths[0][0], cfg.num_classes, 3, padding=1)

    @property
    def feature_channels(self) -> int:
        return self.cfg.feature_channels

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, list]:
        """Normalised image (B, C, H, W) -> (f (B, K, H/4, W/4), skips for decode)."""
        skips = []
        for b in range(SPLIT_BLOCK):
            x = self.enc[b](x)
            size = x.shape[-2:]
            x, idx = F.max_pool2d(x, 2, 2, return_indices=True)
            skips.append((idx, size))
        return x, skips

    def decode(self, f: torch.Tensor, skips: list) -> torch.Tensor:
        """f (B, multiplier*K, H/4, W/4) and the encoder's skips -> logits (B, classes, H, W)."""
        x = f
        skips = list(skips)
        for b in range(SPLIT_BLOCK, len(self.enc)):
            x = self.enc[b](x)
            size = x.shape[-2:]
            x, idx = F.max_pool2d(x, 2, 2, return_indices=True)
            skips.append((idx, size))
        for stage, (idx, size) in zip(self.dec, reversed(skips), strict=True):
            x = stage(_unpool(x, idx, size))
        return self.classifier(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f, skips = self.encode(x)
        return self.decode(f, skips)

    def load_vgg16_bn(self, path: str | os.PathLike) -> None:
        """Initialise the encoder from a local torchvision ``vgg16_bn`` state dict file.

        Only the ``features.*`` tensors are used; any that do not fit (another size, a
        6-channel input) are listed in the error. Loaded with ``weights_only=True``.
        """
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise CheckpointError(f"VGG weights file {path} does not exist") from None
        except Exception as e:  # a corrupt or non-tensor file
            raise CheckpointError(f"cannot read VGG weights from {path}: {e}") from None
        if not isinstance(state, dict):
            raise CheckpointError(f"{path} is not a state dict")
        convs = [m for block in self.enc for layer in block for m in layer
                 if isinstance(m, (nn.Conv2d, nn.BatchNorm2d))]
        # torchvision's vgg16_bn.features: conv, bn, relu (x13, with pools between).
        keys = sorted({int(k.split(".")[1]) for k in state if k.startswith("features.")})
        mods = [k for k in keys if f"features.{k}.weight" in state]
        problems = []
        if len(mods) != len(convs):
            problems.append(f"expected {len(convs)} conv/bn layers under features.*, found "
                            f"{len(mods)}")
        mapping = {}
        for k, m in zip(mods, convs, strict=False):
            for name, t in m.state_dict().items():
                key = f"features.{k}.{name}"
                if key not in state:
                    problems.append(f"{key}: missing")
                elif tuple(state[key].shape) != tuple(t.shape):
                    problems.append(f"{key}: file {tuple(state[key].shape)} != model "
                                    f"{tuple(t.shape)}")
                else:
                    mapping[(id(m), name)] = state[key]
        if problems:
            raise CheckpointError(f"VGG weights in {path} do not fit this {self.cfg.size} "
                                  f"encoder: " + "; ".join(problems[:12]))
        with torch.no_grad():
            for m in convs:
                for name, t in m.named_parameters(recurse=False):
                    t.copy_(mapping[(id(m), name)])
                for name, t in m.named_buffers(recurse=False):
                    if (id(m), name) in mapping:
                        t.copy_(mapping[(id(m), name)])


def _unpool(x: torch.Tensor, idx: torch.Tensor, size) -> torch.Tensor:
    """Max-unpooling by the pooling switches ``idx``. Under
    ``torch.use_deterministic_algorithms(True)`` (where PyTorch refuses max_unpool2d) the
    same scatter is done with ``scatter_``, equal bit for bit: every switch points into
    its own pooling window, so no two values land on one output."""
    if not torch.are_deterministic_algorithms_enabled():
        return F.max_unpool2d(x, idx, 2, 2, output_size=size)
    b, c = x.shape[:2]
    out = x.new_zeros(b, c, size[0] * size[1])
    return out.scatter_(2, idx.reshape(b, c, -1), x.reshape(b, c, -1)).view(b, c, *size)
