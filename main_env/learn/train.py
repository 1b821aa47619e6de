"""Training a perception variant on the Sequence or Cross split, resumably.

Reads top to bottom: the config, the sampler (batch i is a pure function of the seed and
i, so a resumed run draws exactly the batches an uninterrupted one would), the loop, and
checkpointing every ``checkpoint_every`` iterations and at the end: first the resume state
(iteration, weights, optimizer, run identity) in one atomically replaced file, then the
public checkpoint (safetensors + JSON), so a run killed at any moment resumes exactly.

Under ``torchrun --nproc_per_node K`` the same loop runs data-parallel with torch's
DistributedDataParallel (gloo on CPU, nccl on GPU): every rank draws the same global batch
of iteration i and trains on its own slice of it (rank r takes samples r, r + K, ...), so
the global batch, the resume points and the checkpoints are those of a one-process run;
gradients are averaged across ranks, BatchNorm statistics are per rank (as DDP does
without SyncBatchNorm). Rank 0 alone writes; all ranks resume from the same state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate
from tqdm.auto import tqdm

from main_env.config import config_to_dict, derive_rng
from main_env.data.degrade import DegradationConfig
from main_env.data.pairs import CrossPairs, MultiViewSamples, SequencePairs
from main_env.data.schema import CLASS_NAMES
from main_env.data.store import Dataset
from main_env.errors import CheckpointError, ConfigError
from main_env.models.checkpoint import (
    init_from_backbone,
    load_checkpoint,
    paths,
    read_meta,
    save_checkpoint,
)
from main_env.models.main import MainConfig
from main_env.models.variants import build_model, class_weights, compute_loss, get_variant

SPLITS = ("sequence", "cross", "multiview")


@dataclass(frozen=True)
class TrainConfig:
    variant: str = "main"
    split: str = "cross"
    size: str = "lite"
    iterations: int = 1500
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seg_weight: float = 1.0
    corr_weight: float = 1.0
    # Weight of the correspondence loss on degraded cells relative to clean ones: the gain
    # comes from infilling matches where the primary's own features are noise.
    corr_degraded_weight: float = 1.0
    seed: int = 0
    k: int = 1  # Sequence offset
    # Cross only: train on the pairs whose views overlap by at least this fraction.
    min_overlap: float = 0.0
    # Multiview only: peers per sample, drawn at random among the N-1 (None: all), so
    # MAIN learns to pick, per cell, among covering and non-covering peers.
    views: int | None = 2
    # Start from the weights of this checkpoint (same variant and size), e.g. a model
    # trained on Sequence pairs first: a curriculum from small to wide baselines.
    init: str | None = None
    # Scheduled teacher forcing (MAIN variants with the correspondence loss only): the
    # share of samples that sample and select with ground-truth correspondences starts at
    # this value and falls linearly to 0 at ``teacher_forcing_until`` x iterations, so the
    # decoder learns to use peer features before the predicted correspondences are good.
    teacher_forcing: float = 0.5
    teacher_forcing_until: float = 0.6
    checkpoint_every: int = 100
    degradation: DegradationConfig = field(default_factory=DegradationConfig)
    # Start the SegNet from this pretrained backbone (``main-env model pretrain``); the
    # variant's own parts (MAIN's smoother) start fresh. Exclusive with ``init``.
    backbone: str | None = None
    # Per-class weights of the segmentation loss: "none", or "median" / "sqrt" from the
    # class frequencies stored in the backbone (the same weights it was trained with).
    class_weighting: str = "none"
    # MAIN variants: the smoother layout ("dense" or "compact"; "" keeps the variant's).
    smoother: str = ""
    # Sequence and Cross pairs: turn each auxiliary view by a random angle in
    # [-aux_rotation, aux_rotation] degrees (its correspondences with it), so matching
    # learns the headings other drones fly at from pairs that overlap (0: off).
    aux_rotation: float = 0.0

    def __post_init__(self) -> None:
        get_variant(self.variant)
        if self.backbone and self.init:
            raise ConfigError("backbone and init both set; a run starts from one of them")
        if self.class_weighting != "none" and not (self.backbone or self.init):
            raise ConfigError(f"class_weighting {self.class_weighting!r} takes its class "
                              f"frequencies from a backbone (or from the run an init "
                              f"checkpoint continues); set backbone too")
        if self.split not in SPLITS:
            raise ConfigError(f"unknown split {self.split!r}; expected one of {SPLITS}")
        if self.iterations < 1 or self.batch_size < 1:
            raise ConfigError("iterations and batch_size must be positive")


def make_pairs(data, split: str, part: str, seed: int, degradation: DegradationConfig,
               k: int = 1, min_overlap: float = 0.0, progress: bool = False,
               views: int | None = None, aux_rotation: float = 0.0):
    """The sample dataset of ``split`` ("sequence", "cross" or "multiview") on episodes
    of ``part``."""
    if split == "multiview":
        if aux_rotation:
            raise ConfigError("aux_rotation turns the auxiliary view of Sequence and Cross "
                              "pairs; multiview samples do not take it (set it to 0)")
        return MultiViewSamples(data, part, views=views, degradation=degradation, seed=seed)
    if split == "sequence":
        return SequencePairs(data, part, k=k, degradation=degradation, seed=seed,
                             aux_rotation=aux_rotation)
    if split == "cross":
        return CrossPairs(data, part, degradation=degradation, seed=seed,
                          min_overlap=min_overlap, progress=progress,
                          aux_rotation=aux_rotation)
    raise ConfigError(f"unknown split {split!r}; expected one of {SPLITS}")


def model_inputs(variant: str, batch: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The (primary, aux) a variant is fed from a batch of pair samples."""
    v = get_variant(variant)
    primary = batch["primary_clean"] if v.input == "clean" else batch["primary"]
    return primary, (batch["aux"] if v.uses_aux else None)


def _lr(cfg: TrainConfig, it: int) -> float:
    warm = min(1.0, (it + 1) / 50)
    return cfg.lr * warm * 0.5 * (1 + math.cos(math.pi * it / cfg.iterations))


def distributed() -> tuple[int, int]:
    """(rank, world size) of this process: torchrun's, with the process group started
    (nccl where CUDA is available, gloo otherwise); (0, 1) outside torchrun."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1
    import torch.distributed as dist
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _device(device: str | None, world: int) -> torch.device:
    if device in (None, "auto"):
        if not torch.cuda.is_available():
            return torch.device("cpu")
        local = int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else 0
        return torch.device("cuda", local)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available on this machine; "
                          f"expected cpu or auto")
    return torch.device(device)


def _barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


def state_digest(model: torch.nn.Module) -> str:
    """sha256 over a model's parameters and buffers (names, dtypes, bytes)."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        t = v.detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(t.dtype).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def train(cfg: TrainConfig, data: str | os.PathLike | Dataset, out: str | os.PathLike,
          progress: bool = True, vgg_weights: str | None = None,
          max_iterations_this_run: int | None = None, device: str | None = None,
          workers: int = 0) -> Path:
    """Train ``cfg`` on ``data`` into checkpoint ``out``; resumes if ``out`` exists.

    ``workers`` > 0 builds batches in that many DataLoader processes (for a GPU, whose
    steps outrun one core's sample building); the batches, and so the weights, are the
    same as with 0. ``max_iterations_this_run`` stops early (resumable later). Launched by
    torchrun, trains data-parallel (module docstring). ``device``: "auto" (CUDA if
    available, the default), "cpu" or "cuda[:i]"."""
    rank, world = distributed()
    if cfg.batch_size % world:
        raise ConfigError(f"batch_size {cfg.batch_size} does not split over {world} "
                          f"processes; expected a multiple of the process count")
    dev = _device(device, world)
    ds = data if isinstance(data, Dataset) else Dataset(data)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.variant, cfg.size, (ds.height, ds.width),
                        main_config=_main_config(cfg))
    if vgg_weights:
        model.net.load_vgg16_bn(vgg_weights)
    frequency, seg_class_weight = _initial_weights(cfg, model, dev)
    model.to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    weights, _ = paths(out)
    state_path = weights.with_suffix(".train.pt")
    cfg_doc = config_to_dict(cfg)
    start = _resume_ranks(cfg, cfg_doc, out, model, opt, state_path, rank, world)
    if start >= cfg.iterations:
        return weights
    net = model if world == 1 else torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[dev.index] if dev.type == "cuda" else None,
        find_unused_parameters=False)
    pairs = make_pairs(ds, cfg.split, "train", cfg.seed, cfg.degradation, cfg.k,
                       cfg.min_overlap, progress, cfg.views, cfg.aux_rotation)
    pairs.preload(progress=progress and rank == 0)
    meta = {"train_config": cfg_doc, "dataset": _dataset_id(ds), "split": cfg.split,
            "processes": world, "device": dev.type,
            # so a run continuing this one (--init) weights its loss alike
            **({"class_frequency": frequency} if frequency else {})}
    stop = cfg.iterations if max_iterations_this_run is None else min(
        cfg.iterations, start + max_iterations_this_run)
    bar = tqdm(total=cfg.iterations, initial=start, desc=f"train {cfg.variant}/{cfg.split}",
               unit="it", disable=not progress or rank != 0)
    model.train()
    t_last, losses = time.perf_counter(), deque(maxlen=50)
    try:
        stream = _batch_stream(IterationBatches(pairs, cfg, getattr(model, "cfg", None),
                                                rank, world), start, stop, workers)
        for it in range(start, stop):
            batch, forced = next(stream)
            batch = {k: v.to(dev) for k, v in batch.items()}
            primary, aux = model_inputs(cfg.variant, batch)
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, it)
            out_ = net(primary, aux, **_forced(forced, batch, rank, world))
            loss, parts = compute_loss(model, out_, batch["label"], batch["corr"],
                                       cfg.seg_weight, cfg.corr_weight,
                                       _cell_weight(cfg, model, batch["mask"]),
                                       seg_class_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(parts)
            bar.update(1)
            bar.set_postfix({k: f"{np.mean([p[k] for p in losses]):.3f}" for k in parts})
            done = it + 1
            if done % cfg.checkpoint_every == 0 or done == stop:
                now = time.perf_counter()
                if world > 1:
                    meta["rank_digests"] = _gather_digests(model, world)
                if rank == 0:
                    save_run(out, model, opt, state_path, done, meta, losses, now - t_last)
                _barrier(world)
                t_last = now
    finally:
        bar.close()
    return weights


def _resume_ranks(cfg: TrainConfig, cfg_doc: dict, out, model, opt, state_path: Path,
                  rank: int, world: int) -> int:
    """The iteration to start at, every process resumed from the checkpoint: rank 0
    first, alone, since it may finish a torn checkpoint (one writer)."""
    start = _resume(cfg, cfg_doc, out, model, opt, state_path) if rank == 0 else 0
    _barrier(world)
    if rank != 0:
        start = _resume(cfg, cfg_doc, out, model, opt, state_path, repair=False)
    return start


def _initial_weights(cfg: TrainConfig, model, dev) -> tuple[dict | None,
                                                             torch.Tensor | None]:
    """Load ``--init``'s or ``--backbone``'s weights into ``model``; (the class
    frequencies they record, the loss's class weights from them on ``dev``, or None)."""
    frequency = None
    if cfg.init:
        loaded, init_meta = load_checkpoint(cfg.init, cfg.variant, cfg.size)
        if getattr(loaded, "cfg", None) != getattr(model, "cfg", None):
            raise CheckpointError(f"--init {cfg.init} has MAIN config {loaded.cfg}, this "
                                  f"variant {model.cfg}; expected the same layout")
        model.load_state_dict(loaded.state_dict())
        frequency = init_class_frequency(init_meta)
    if cfg.backbone:
        frequency = init_from_backbone(model, cfg.backbone).get("class_frequency")
    if cfg.class_weighting == "none":
        return frequency, None
    if not frequency:
        raise ConfigError(f"class_weighting {cfg.class_weighting!r}: {cfg.backbone or cfg.init}"
                          f" records no class frequencies (not a backbone, nor trained "
                          f"from one); use class_weighting 'none' or start from a "
                          f"backbone")
    return frequency, class_weights([frequency.get(n, 0.0) for n in CLASS_NAMES],
                                    cfg.class_weighting).to(dev)


def _batch_stream(batches, start: int, stop: int, workers: int):
    """The batches of iterations ``start``..``stop``, in order: built here, or (``workers``
    > 0) by that many DataLoader processes."""
    if workers > 0:
        return iter(torch.utils.data.DataLoader(
            batches, batch_size=None, sampler=range(start, stop), num_workers=workers,
            prefetch_factor=4, persistent_workers=False))
    return (batches[it] for it in range(start, stop))


def _main_config(cfg: TrainConfig) -> MainConfig | None:
    """The MAIN config a run builds (the variant's, with ``smoother`` if set)."""
    registered = get_variant(cfg.variant).main_config
    if not cfg.smoother:
        return None
    if registered is None:
        raise ConfigError(f"smoother {cfg.smoother!r} set for variant {cfg.variant!r}, "
                          f"which has no smoothing network; expected a MAIN variant")
    return dataclasses.replace(registered, smoother=cfg.smoother)


def _gather_digests(model: torch.nn.Module, world: int) -> list[str]:
    """Every rank's ``state_digest``, in rank order (they must agree under DDP). Rank 0's
    buffers (BatchNorm statistics, which each rank updates from its own slice) are first
    broadcast, as DDP does at the start of every forward, so the ranks hold the state
    rank 0 saves."""
    for b in model.buffers():
        torch.distributed.broadcast(b, 0)
    out: list = [None] * world
    torch.distributed.all_gather_object(out, state_digest(model))
    return out


def init_class_frequency(meta: dict, depth: int = 8) -> dict | None:
    """The class frequencies of the run an ``init`` checkpoint (its ``meta``) came from:
    recorded in it, or, for checkpoints written before they were, those of the backbone
    its training config names or of the checkpoint it was itself started from (followed
    back ``depth`` links at most), where those can still be read; else None."""
    if meta.get("class_frequency"):
        return meta["class_frequency"]
    cfg = meta.get("train_config") or {}
    for stem in (cfg.get("backbone"), cfg.get("init")):
        if stem and depth > 0:
            try:
                found = init_class_frequency(read_meta(stem), depth - 1)
            except (CheckpointError, OSError):
                found = None
            if found:
                return found
    return None


def _resume(cfg: TrainConfig, cfg_doc: dict, out, model, opt, state_path: Path,
            repair: bool = True) -> int:
    return resume_run(cfg_doc, _identity, cfg.variant, cfg.size, cfg.iterations, out, model,
                      opt, state_path, repair)


def resume_run(cfg_doc: dict, identity, variant: str, size: str, iterations: int, out,
               model, opt, state_path: Path, repair: bool = True) -> int:
    """Load what a previous run of this config left and return its iteration (0: none).

    ``identity`` maps a stored config document to what makes two runs the same run. The
    resume state (``.train.pt``: iteration, weights, optimizer, run identity) is one
    file replaced atomically, so a run killed at any moment resumes from its last state
    exactly; the public checkpoint beside it is rewritten from that state if the kill tore
    it. Older runs without weights in their state resume from the checkpoint."""
    weights, _ = paths(out)
    want = identity(cfg_doc)
    st = torch.load(state_path, map_location="cpu", weights_only=True) \
        if state_path.exists() else None
    if st is not None and "model" in st:
        if identity(json.loads(st["identity"])) != want:
            raise CheckpointError(f"{state_path} holds a run with another training config "
                                  f"({_differs(identity(json.loads(st['identity'])), want)}); "
                                  f"choose another --out or delete it")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        start = int(st["iteration"])
        try:
            ok = int(load_checkpoint(out, variant, size)[1].get("iteration", -1)) == start
        except CheckpointError:
            ok = False
        if not ok and repair:  # killed between the state and the checkpoint: finish it
            meta = json.loads(st["meta"])
            save_checkpoint(out, model, {**meta, "iteration": start})
        return start
    if not weights.exists():
        return 0
    meta = read_meta(out)
    stored = identity(meta.get("train_config"))
    if stored != want:
        raise CheckpointError(f"{weights} holds a run with another training config "
                              f"({_differs(stored, want)}); choose another --out or delete it")
    loaded, meta = load_checkpoint(out, variant, size)
    model.load_state_dict(loaded.state_dict())
    start = int(meta.get("iteration", 0))
    if st is not None and start < iterations and int(st["iteration"]) == start:
        opt.load_state_dict(st["optimizer"])
    return start


def _differs(stored: dict | None, want: dict | None) -> str:
    """Which fields of two run identities differ, for the refusal's message."""
    if stored is None or want is None:
        return "no stored training config"
    keys = sorted(k for k in set(stored) | set(want) if stored.get(k) != want.get(k))
    return ", ".join(f"{k}: stored {stored.get(k)!r}, asked {want.get(k)!r}" for k in keys[:6])


def save_run(out, model, opt, state_path: Path, iteration: int, meta: dict, losses: deque,
             seconds: float, identity=None) -> None:
    """Write the resume state (one atomic file), then the public checkpoint."""
    summary = {k: float(np.mean([p[k] for p in losses])) for k in losses[-1]} if losses else {}
    prev = {}
    try:
        prev = read_meta(out).get("train_log", {})
    except CheckpointError:
        pass
    log = {"seconds": prev.get("seconds", 0.0) + seconds, "recent_loss": summary}
    full = {**meta, "train_log": log}
    # The resume state first, in one atomic file; then the public checkpoint.
    state_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = state_path.with_suffix(".tmp")
    torch.save({"iteration": iteration, "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "identity": json.dumps((identity or _identity)(meta["train_config"]),
                                       sort_keys=True),
                "meta": json.dumps(full)}, tmp)
    os.replace(tmp, state_path)
    save_checkpoint(out, model, {**full, "iteration": iteration})


def _cell_weight(cfg: TrainConfig, model, mask: torch.Tensor) -> torch.Tensor | None:
    """(B, Hs, Ws) weights of the correspondence loss per primary cell, or None."""
    if cfg.corr_degraded_weight == 1.0 or not isinstance(getattr(model, "cfg", None),
                                                          MainConfig):
        return None
    stride = mask.shape[-1] // model.grid[1]
    cells = torch.nn.functional.max_pool2d(mask[:, None].float(), stride)[:, 0]
    return 1.0 + (cfg.corr_degraded_weight - 1.0) * cells


class IterationBatches(torch.utils.data.Dataset):
    """Item ``it``: (this rank's slice of the collated batch of iteration ``it``, its
    teacher-forcing flags or None). A pure function of (seed, it), so batches are the same
    built in the loop or in DataLoader workers, in any order."""

    def __init__(self, pairs, cfg: TrainConfig, main_cfg, rank: int, world: int) -> None:
        self.pairs, self.cfg, self.main_cfg = pairs, cfg, main_cfg
        self.rank, self.world = rank, world

    def __len__(self) -> int:
        return self.cfg.iterations

    def __getitem__(self, it: int):
        rng = derive_rng(self.cfg.seed, 3, it)
        idx = rng.integers(0, len(self.pairs), self.cfg.batch_size)
        forced = _forcing(self.cfg, self.main_cfg, it, idx, rng)
        batch = default_collate([self.pairs[int(i)] for i in idx[self.rank::self.world]])
        return batch, forced


def _forcing(cfg: TrainConfig, main_cfg, it: int, idx: np.ndarray, rng) -> np.ndarray | None:
    """Which samples of the global batch ``idx`` are teacher-forced this iteration (None
    for variants without it). Drawn for the whole batch, so every rank draws alike."""
    if not isinstance(main_cfg, MainConfig):
        return None
    if not main_cfg.sim_loss or cfg.teacher_forcing <= 0:
        return None  # NoSimLoss never sees ground-truth correspondences
    p = cfg.teacher_forcing * max(0.0, 1.0 - it / (cfg.teacher_forcing_until * cfg.iterations))
    return rng.random(len(idx)) < p


def _forced(on: np.ndarray | None, batch: dict, rank: int, world: int) -> dict:
    """The ``forced_corr`` argument for this rank's slice of the batch."""
    if on is None:
        return {}
    corr = batch["corr"]
    corr = corr[:, None] if corr.dim() == 3 else corr
    mine = torch.as_tensor(on)[rank::world].to(corr.device)  # a DataLoader gives a tensor
    return {"forced_corr": torch.where(mine[:, None, None, None], corr,
                                       torch.full_like(corr, -1))}


def _identity(cfg_doc: dict | None) -> dict | None:
    """What makes two runs the same run (how often it checkpoints does not)."""
    if cfg_doc is None:
        return None
    # A field added later reads as its default (which keeps the earlier behaviour), so
    # runs written before it existed still resume and count as the same run.
    full = {**config_to_dict(TrainConfig()), **cfg_doc}
    return {k: v for k, v in full.items() if k != "checkpoint_every"}


def _dataset_id(ds: Dataset) -> dict:
    m = ds.manifest
    return {"preset": m.get("preset"), "seed": m.get("seed"),
            "schema_version": m.get("schema_version"),
            "generator_version": m.get("generator", {}).get("version"),
            "episodes": len(ds.episodes)}
