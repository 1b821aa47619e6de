"""What a drone computes with on board, built from the configuration alone: its MAIN's
perception service (the alignment mode of a registered swarm) and its learned key model.
The environment and the per-drone runtime (``deploy/swarm.py``) build it here, so a drone
process needs no dataset and no world to run the environment's perception.
"""

from __future__ import annotations

import torch

from main_env.env.comm import MessageSizes, message_sizes
from main_env.env.config import EnvConfig
from main_env.env.perception import PerceptionService
from main_env.errors import ConfigError
from main_env.models.main import MAIN
from main_env.models.registration import DEPTH_FACTOR


def perception_for(cfg: EnvConfig, model: MAIN, key_net=None) -> PerceptionService:
    """MAIN served as ``cfg`` configures it (cache bound, registered alignment, reply
    kind), with ``key_net`` (a learned key model, or None for pooled keys)."""
    service = PerceptionService(model, cache_mb=cfg.cache_mb * 0.75)
    if cfg.registered:
        service.aligner, service.send = cfg.aligner, cfg.send
        # a whole-map reply's confirmation is measured where the feedback shows it (an
        # outcome table's build asks for it too: ``PerceptionService.confirming``)
        service.confirm = cfg.send == "all" and bool(cfg.observe_feedback)
    service.key_net = key_net
    return service


def swarm_sizes(cfg: EnvConfig, model: MAIN, h: int, w: int, key_dim: int) -> MessageSizes:
    """Every message size of a swarm of ``cfg`` whose drones run ``model`` on (h, w)
    images with keys of ``key_dim``: the local pooling stages' shapes come from one
    encoder pass on a blank image."""
    with torch.no_grad():
        _, skips = model.encode(torch.zeros(1, 3, h, w, dtype=torch.uint8))
    return message_sizes(
        model.net.feature_channels, model.grid, [tuple(i.shape[1:]) for i, _ in skips],
        key_dim, cfg.codec, cfg.key_codec, peer_switches=model.cfg.switches == "peer",
        registered=cfg.registered, depth_shape=(h // DEPTH_FACTOR, w // DEPTH_FACTOR),
        send=cfg.send, observe_poses=cfg.observe_poses)


def open_need_map(spec, height: int, width: int):
    """The learned need map a config names ("learned": the shipped one, else a
    checkpoint path), refused if it was trained on another image size."""
    from main_env.models.needmap import load_need_map

    nm = load_need_map(None if str(spec) == "learned" else spec)
    if nm.image_size != (height, width):
        raise ConfigError(f"need_map {spec} was trained on {nm.image_size[0]}x"
                          f"{nm.image_size[1]} images; this dataset's are {height}x{width} "
                          f"(train one for it with `main-env model need-map`)")
    return nm


def open_key_model(stem, model: MAIN) -> tuple:
    """(key model, its fingerprint) of ``stem`` (None: the shipped one), refused if it was
    trained for another MAIN or feature width."""
    from main_env.env.precompute import model_fingerprint
    from main_env.models.keys import load_keys, shipped_keys

    if stem is None:
        stem = shipped_keys()
        if not stem.with_suffix(".json").exists():
            raise ConfigError("key_source='learned' needs key_model=STEM: no key model "
                              "ships with this version (make one with `main-env model "
                              "keys`)")
    net, _ = load_keys(stem, main_fingerprint=model_fingerprint(model),
                       channels=model.net.feature_channels)
    return net, model_fingerprint(net)  # config + weights, as MAIN's
