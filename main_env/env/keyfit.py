"""Fitting the learned keys (``main-env model keys``): a ``KeyNet`` fitted, MAIN fixed, to
MAIN's exact per-peer gains read from a training-split outcome table (target ``gain``; or,
with ``live_gains``, computed by MAIN for each single peer of each degraded receiver, which
needs no table), or to the ground-truth coverage, which needs no MAIN run and so can use
any dataset's training split cheaply (target ``coverage``).

Data: per (episode, timestep) every drone's feature map, clean and per pool variant (MAIN's
encoder, average-pooled ``pool`` x ``pool`` and held in float16), and per (degraded
configuration, receiver, peer) the gain in region mIoU points of fusing that one peer's
features over the receiver's local output (lag 0). A batch is a set of timesteps: each
frame's key and query are computed once and every (configuration, receiver) of the
timestep is scored against them. The loss is the Huber loss of the score against
gain / ``GAIN_SCALE`` (or the coverage share); clean receivers (five per configuration)
weigh one fifth of a degraded one each, so *when* to ask is learned without drowning
*whom*.

The last ``val_episodes`` training episodes are held out; the epoch kept is the one whose
argmax peer gains most on them (degraded receivers). Nothing here reads the test split.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from main_env.env.actions import peer_order, peer_table
from main_env.env.outcomes import configurations, table_identity
from main_env.env.perception import Job, sent_messages
from main_env.env.precompute import identity_diff, model_fingerprint
from main_env.errors import ConfigError, DatasetError
from main_env.files import atomic_write_bytes, atomic_write_json, read_json, sha256_file
from main_env.models.keys import GAIN_SCALE, KeyConfig, KeyNet, save_keys


@dataclass(frozen=True)
class KeyTrainConfig:
    key_dim: int = 16
    hidden: int = 64
    pool: int = 4
    epochs: int = 40
    batch_steps: int = 32  # timesteps per batch
    lr: float = 2e-3
    weight_decay: float = 1e-4
    clean_weight: float = 0.2  # a clean receiver's weight next to a degraded one's
    val_episodes: int = 1  # the split's last episodes (the demo preset has 3 for training)
    seed: int = 0
    pooled_path: bool = False  # the heads also read the pooled key (KeyConfig.pooled_path)
    loss: str = "huber"  # huber: regress the target; rank: pick the best of "nobody" + peers


LOSSES = ("huber", "rank")


def _loss(pred: torch.Tensor, goal: torch.Tensor, weight: torch.Tensor, kind: str):
    """The fit's loss over (B, C, N, P) scores. ``huber``: each score against its target.
    ``rank``: per receiver a softmax over asking nobody (logit 0, value 0) and each peer
    (logit = its score), cross-entropy against the best of them by target, so one loss
    says *when* (nobody is best for a clean drone) and *whom*."""
    if kind == "huber":
        per = torch.nn.functional.huber_loss(pred, goal, reduction="none", delta=1.0)
        return (per * weight).sum() / weight.expand_as(pred).sum()
    logits = torch.cat([torch.zeros_like(pred[..., :1]), pred], -1)
    best = torch.cat([torch.zeros_like(goal[..., :1]), goal], -1).argmax(-1)
    ce = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]),
                                           best.reshape(-1), reduction="none")
    w = weight[..., 0].expand(pred.shape[:-1])
    return (ce.reshape(w.shape) * w).sum() / w.sum()


def _live_gains(env, t: int, configs: list) -> np.ndarray:
    """MAIN's gains (points, float32 (C, N, P)) at ``t`` of fusing each single peer over
    the degraded receivers' local outputs, computed live (lag 0, no faults); clean
    receivers are not scored and get 0 (their asking is what the clean weight and the
    rank loss's "nobody" teach against)."""
    world, n, cfg = env.world, env.n, env.config
    gains = np.zeros((len(configs), n, n - 1), np.float32)
    for c, assignment in enumerate(configs):
        world.set_configuration(assignment)
        for a in sorted(world.degraded):
            own = world.frame_key(a, t)
            sent = sent_messages(world, cfg, t, faults=False)
            jobs = [Job(own)] + [Job(own, (sent[b],)) for b in peer_order(n, a)]
            region = env.score_jobs(jobs)[:, 1]
            gains[c, a] = (region[1:] - region[0]) * 100
    return gains


def _episode_data(env, ep, configs: list, pool: int, live_gains: bool, bar) -> dict:
    """``key_data``'s arrays for one episode: features (T, N, V, K, h, w) float16,
    coverage (T, C, N, P) and gains (T, C, N, P) or None."""
    world, n, table = env.world, env.n, env.outcomes
    world.use_episode(ep)
    arrays = table.episode(ep.name) if table is not None else None
    rows, scores = ((np.asarray(arrays["rows"]), np.asarray(arrays["scores"]))
                    if arrays is not None else (None, None))
    feats, gains, cover = [], [], []
    with torch.no_grad():
        for t in range(ep.num_steps):
            frames = [k for d in range(n) for k in world.pool_keys(d, t)]
            imgs = torch.from_numpy(np.stack([world.image(k) for k in frames]))
            f, _ = env.model.infer_encode(imgs.permute(0, 3, 1, 2).contiguous())
            f = torch.nn.functional.avg_pool2d(f.float(), pool)
            feats.append(f.half().reshape(n, -1, *f.shape[1:]).numpy())
            if arrays is not None:
                region = scores[rows[t, 0], 1]  # (C, N, 2^P)
                single = region[..., 1 << np.arange(n - 1)]  # (C, N, P)
                gains.append(((single - region[..., :1]) * 100).astype(np.float32))
                cover.append(np.asarray(arrays["coverage"][t, 0]))
            else:
                cov = np.zeros((len(configs), n, n - 1), np.float32)
                for c, assignment in enumerate(configs):
                    world.set_configuration(assignment)
                    cov[c] = world.coverage(t, t)
                cover.append(cov)
                if live_gains:
                    gains.append(_live_gains(env, t, configs))
            bar.update(1)
    return {"features": np.stack(feats), "coverage": np.stack(cover),
            "gains": np.stack(gains) if gains else None}


def key_data(env, pool: int, progress: bool = True, live_gains: bool = False,
             parts: str | os.PathLike | None = None) -> dict:
    """Everything the fit reads, from ``env``'s split. Returns features float16
    (S, N, V, K, h, w) (S timesteps, V = 1 + pool variants), coverage float32 (S, C, N, P)
    (ground truth: the share of the receiver's degraded cells each peer sees), gains
    float32 (S, C, N, P) in points (from ``env``'s outcome table; with ``live_gains`` and
    no table, computed by MAIN for single peers of degraded receivers: ``_live_gains``;
    else None), the frame index (C, N) of each drone per configuration, the peers (N, P),
    and the episode of each timestep. ``parts``: a folder where each episode's arrays are
    written as it is done and read back instead of recomputed, so a stopped run resumes by
    episode (the caller checks that the folder was made for this environment)."""
    table = env.outcomes
    world, n = env.world, env.n
    configs = configurations(env)
    variant = np.zeros((len(configs), n), np.int64)
    for c, assignment in enumerate(configs):
        for d, v in assignment:
            variant[c, d] = 1 + v
    peers = peer_table(n)
    episodes = [e for e in world.episodes if table is None or table.episode(e.name) is not None]
    if not episodes:
        raise ConfigError(f"outcome table {table.root} holds none of the {env.config.split} "
                          f"split's episodes; build it with --split {env.config.split}")
    folder = Path(parts) if parts is not None else None
    done = {}
    if folder is not None:
        for ep in episodes:
            part = folder / f"{ep.name}.npz"
            if part.exists():
                try:
                    done[ep.name] = _read_npz(part)
                except (OSError, ValueError) as err:
                    raise DatasetError(f"key data part {part} is unreadable ({err}); delete "
                                       f"it to recompute that episode") from err
                done[ep.name].setdefault("gains", None)
    steps = sum(e.num_steps for e in episodes if e.name not in done)
    bar = tqdm(total=steps, desc="key data", unit="step", disable=not progress)
    per = []
    for ep in episodes:
        if ep.name in done:
            per.append(done[ep.name])
            continue
        got = _episode_data(env, ep, configs, pool, live_gains, bar)
        if folder is not None:
            _write_npz(folder / f"{ep.name}.npz", got)
        per.append(got)
    bar.close()
    has_gains = all(p["gains"] is not None for p in per)
    return {"features": np.concatenate([p["features"] for p in per]),
            "gains": np.concatenate([p["gains"] for p in per]) if has_gains else None,
            "coverage": np.concatenate([p["coverage"] for p in per]), "variant": variant,
            "peers": peers,
            "episode": np.concatenate([np.full(len(p["features"]), i)
                                       for i, p in enumerate(per)]),
            "episodes": [e.name for e in episodes]}


CACHE_FORMAT = "main-env-key-data"


def _write_npz(path: Path, arrays: dict) -> None:
    """``arrays`` (None values left out) as one .npz, written atomically."""
    buf = io.BytesIO()
    np.savez(buf, **{k: v for k, v in arrays.items() if v is not None})
    atomic_write_bytes(path, buf.getvalue())


def _read_npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def key_data_identity(env, pool: int, live_gains: bool = False) -> dict:
    """What a cached ``key_data`` depends on: MAIN, the recording and split, the frames'
    degradations (the environment's table identity covers them) and the feature pooling;
    and where the gains came from: an outcome table (any table the environment accepts has
    this identity, so holds the same gains), MAIN live, or nowhere."""
    ident = table_identity(env)
    ident.update(format=CACHE_FORMAT, split=env.config.split, pool=int(pool),
                 gains="table" if env.outcomes is not None else "live" if live_gains else None)
    return ident


def cached_key_data(env, pool: int, cache: str | os.PathLike, progress: bool = True,
                    live_gains: bool = False) -> dict:
    """``key_data`` read from ``cache`` (an .npz with a .json identity beside it) when it
    was made for this environment and pool, else computed and written there. A cache made
    for another environment is refused naming the fields, never overwritten; one whose
    bytes do not match their recorded sha256 is refused too. While it is computed, each
    finished episode is kept in ``<stem>.parts/`` beside it, so a stopped run resumes by
    episode; the folder is removed once the cache is written."""
    path = Path(cache)
    if path.suffix != ".npz":
        raise ConfigError(f"key data cache must be an .npz file, got {path}")
    meta = path.with_suffix(".json")
    want = key_data_identity(env, pool, live_gains)
    if meta.exists():
        have = read_json(meta, DatasetError)
        diff = identity_diff(have.get("identity", {}), want)
        if diff:
            raise ConfigError(f"key data cache {path} was made with other "
                              f"{', '.join(diff)}; choose another file or delete {path} and "
                              f"{meta}")
        if not path.exists() or sha256_file(path) != have["sha256"]:
            raise DatasetError(f"key data cache {path} is missing or does not match its "
                               f"recorded sha256 {have['sha256']}; delete {meta} to rebuild it")
        data = _read_npz(path)
        data["episodes"] = list(have["episodes"])
        if "gains" not in data:
            data["gains"] = None
        return data
    parts = path.with_name(path.stem + ".parts")
    parts_meta = parts / "identity.json"
    if parts_meta.exists():
        diff = identity_diff(read_json(parts_meta, DatasetError).get("identity", {}), want)
        if diff:
            raise ConfigError(f"key data parts {parts} (a stopped fit's finished episodes) "
                              f"were made with other {', '.join(diff)}; choose another cache "
                              f"file or delete {parts}")
    else:
        parts.mkdir(parents=True, exist_ok=True)
        atomic_write_json(parts_meta, {"identity": want})
    data = key_data(env, pool, progress, live_gains, parts=parts)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_npz(path, {k: v for k, v in data.items() if k != "episodes"})
    atomic_write_json(meta, {"identity": want, "episodes": data["episodes"],
                             "sha256": sha256_file(path)})
    shutil.rmtree(parts)
    return data


def _forward(net: KeyNet, data: dict, steps: np.ndarray) -> torch.Tensor:
    """Predicted gains (len(steps), C, N, P) in GAIN_SCALE units."""
    f = torch.from_numpy(data["features"][steps])  # (B, N, V, K, h, w)
    b, n, v = f.shape[:3]
    flat = f.reshape(b * n * v, *f.shape[3:]).float()
    keys = net.keys(flat, pooled=True).reshape(b, n, v, -1)
    queries = net.queries(flat, pooled=True).reshape(b, n, v, -1)
    variant = torch.from_numpy(data["variant"])  # (C, N)
    peers = torch.from_numpy(data["peers"])  # (N, P)
    drones = torch.arange(n)
    q = queries[:, drones[None, :], variant]  # (B, C, N, D)
    kv = keys[:, drones[None, :], variant]  # (B, C, N, D): each drone's key per config
    k = kv[:, :, peers]  # (B, C, N, P, D)
    c = variant.shape[0]
    s = net.score(q.reshape(-1, q.shape[-1]), k.reshape(-1, n - 1, k.shape[-1]))
    return s.reshape(b, c, n, n - 1)


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a score from ``pos`` > one from ``neg``), ties counted half (Mann-Whitney)."""
    both = np.concatenate([pos, neg])
    order = both.argsort(kind="stable")
    ranks = np.empty(len(both))
    ranks[order] = np.arange(1, len(both) + 1)
    for v in np.unique(both):  # average the ranks of ties
        tie = both == v
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2)
                 / (len(pos) * len(neg)))


def evaluate_keys(net: KeyNet, data: dict, steps: np.ndarray, batch: int = 64) -> dict:
    """On ``steps``, for degraded receivers: the coverage of the peer the keys score best
    against the best coverage (what the Oracle asks), how often that peer is the Oracle's;
    with gains, the mean gain (points) of the keys' peer, of the Oracle's peer and of the
    hindsight best one. And the AUC with which a receiver's best score tells degraded
    receivers from clean ones (when to ask)."""
    net.eval()
    with torch.no_grad():
        pred = torch.cat([_forward(net, data, steps[i:i + batch])
                          for i in range(0, len(steps), batch)]).numpy()
    degraded = data["variant"] > 0  # (C, N)
    pd, cd = pred[:, degraded], data["coverage"][steps][:, degraded]  # (S, R, P)
    pick = pd.argmax(-1)[..., None]
    oracle = cd.argmax(-1)[..., None]
    out = {"pick_coverage": float(np.take_along_axis(cd, pick, -1).mean()),
           "oracle_coverage": float(cd.max(-1).mean()),
           "pick_is_oracle": float((pick == oracle).mean()),
           "when_auc": _auc(pd.max(-1).ravel(), pred[:, ~degraded].max(-1).ravel()),
           "receivers": int(pick.size)}
    if data["gains"] is not None:
        gd = data["gains"][steps][:, degraded]
        out.update({"pick_gain": float(np.take_along_axis(gd, pick, -1).mean()),
                    "oracle_gain": float(np.take_along_axis(gd, oracle, -1).mean()),
                    "best_gain": float(gd.max(-1).mean())})
    return out


TARGETS = ("gain", "coverage")


def train_keys(env, cfg: KeyTrainConfig, out: str | os.PathLike, target: str = "gain",
               progress: bool = True, data: dict | None = None,
               cache: str | os.PathLike | None = None, live_gains: bool = False) -> dict:
    """Fit a KeyNet on ``env``'s split to ``target``: MAIN's gain per peer (needs the
    environment's outcome table; the score is in units of GAIN_SCALE points) or the
    ground-truth coverage (any dataset; the score is the predicted share). Keep the epoch
    whose best-scored peer does best on the held-out episodes (gain, else coverage);
    write ``out``.{safetensors,json}. ``cache``: an .npz where the fit data (MAIN's
    pooled features of every frame: most of a large fit's time) is kept between fits
    (``cached_key_data``). ``live_gains``: target ``gain`` without a table, MAIN scoring
    each single peer of each degraded receiver (``_live_gains``). Returns the record."""
    if target not in TARGETS:
        raise ConfigError(f"target must be one of {TARGETS}, got {target!r}")
    if cfg.loss not in LOSSES:
        raise ConfigError(f"loss must be one of {LOSSES}, got {cfg.loss!r}")
    started = time.perf_counter()
    if data is None:
        live = live_gains and env.outcomes is None
        data = (cached_key_data(env, cfg.pool, cache, progress, live) if cache is not None
                else key_data(env, cfg.pool, progress, live))
    if target == "gain" and data["gains"] is None:
        raise ConfigError("target 'gain' reads MAIN's gains from an outcome table; make the "
                          "environment with outcomes=TABLE (`main-env env precompute "
                          "--outcomes --split train`), compute single-peer gains live "
                          "(live_gains=True, --live-gains) or train on target 'coverage'")
    n_eps = len(data["episodes"])
    if not 0 < cfg.val_episodes < n_eps:
        raise ConfigError(f"val_episodes must be in 1..{n_eps - 1} (the split has {n_eps} "
                          f"episodes), got {cfg.val_episodes}")
    is_val = data["episode"] >= n_eps - cfg.val_episodes
    fit_steps, val_steps = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    k = data["features"].shape[3]
    net = KeyNet(KeyConfig(channels=k, key_dim=cfg.key_dim, hidden=cfg.hidden, pool=cfg.pool,
                           pooled_path=cfg.pooled_path))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs)
    degraded = torch.from_numpy(data["variant"] > 0)
    weight = torch.where(degraded, 1.0, cfg.clean_weight)[None, :, :, None]
    goal = data["gains"] / GAIN_SCALE if target == "gain" else data["coverage"]
    select = "pick_gain" if data["gains"] is not None else "pick_coverage"
    best, best_state, history = None, None, []
    for epoch in tqdm(range(cfg.epochs), desc="key fit", disable=not progress):
        net.train()
        order = rng.permutation(fit_steps)
        total = 0.0
        for i in range(0, len(order), cfg.batch_steps):
            steps = order[i:i + cfg.batch_steps]
            pred = _forward(net, data, steps)
            loss = _loss(pred, torch.from_numpy(goal[steps]), weight, cfg.loss)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(steps)
        sched.step()
        metrics = evaluate_keys(net, data, val_steps)
        history.append({"epoch": epoch + 1, "loss": total / len(fit_steps), **metrics})
        if best is None or metrics[select] > best[select]:
            best = history[-1]
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    net.eval()
    record = {"target": target, "train": asdict(cfg), "split": env.config.split,
              "episodes": data["episodes"], "val_episodes": data["episodes"][-cfg.val_episodes:],
              "selected_by": select, "best": best, "history": history,
              "table": str(env.outcomes.root) if env.outcomes is not None else None,
              "live_gains": bool(live_gains and env.outcomes is None),
              "pool_variants": int(data["features"].shape[2] - 1),
              "seconds": round(time.perf_counter() - started, 1)}
    save_keys(out, net, model_fingerprint(env.model), record)
    return record
