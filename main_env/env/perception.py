"""The perception service: MAIN inference for the environment, batched and cached.

Everything is keyed by what determines it, so results are reused across steps, episodes
and agents: a ``FrameKey`` (``world.py``) names an encoder input; the
encoder output (features plus the pooling indices the drone keeps for its own decoder) is
cached per frame key, an alignment per (receiver frame, sender frame, codec), and a
decoded segmentation per (receiver frame, delivered set). All misses of one step are
computed together: one encoder batch, one alignment batch, one decoder batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch

from main_env.data.sensors import dirty_cells, vouched
from main_env.env.aligner import Aligner, Pose
from main_env.env.cache import ByteLRU
from main_env.env.comm import apply_codec, as_sent
from main_env.env.world import FrameKey
from main_env.models import switches
from main_env.models.main import MAIN, Match
from main_env.models.registration import (
    Alignment,
    cell_stride,
    matched_index,
    received_geometry,
    warp,
)
from main_env.models.segnet import class_ids


class Message(NamedTuple):
    """A feature message a receiver fuses: the sender's frame, the codec it travelled
    through, an injected fault of a broken sender (None, "nan", "zero" or "stale"), in a
    registered swarm the episode's pose draw whose pose and depth estimates align it
    (None: unregistered, MAIN's learned matching aligns it), and the frame whose features
    it carries where that is not the sender's (a stale sender's: its geometry is its
    current frame's, its features another timestep's)."""

    sender: FrameKey
    codec: str
    fault: str | None = None
    pose_draw: int | None = None
    source: FrameKey | None = None

    @property
    def carried(self) -> FrameKey:
        """The frame whose encoder features the message holds."""
        return self.sender if self.source is None else self.source


def sent_messages(world, config, t_send: int, faults: bool = True) -> list[Message]:
    """Every drone's Message from ``t_send``, as the link carries it in a swarm of
    ``config`` (an ``EnvConfig``) over ``world``: the feature codec, a broken drone's
    fault and stale source (``World.fault``, ``World.carried``; ``faults=False``: none)
    and the episode's pose draw."""
    return [Message(world.frame_key(b, t_send), config.codec,
                    world.fault(b) if faults else None, world.pose_draw,
                    world.carried(b, t_send) if faults else None) for b in range(world.n)]


class Job(NamedTuple):
    """One segmentation to compute: a receiver's frame and the messages delivered to it
    (none: the local-only output)."""

    receiver: FrameKey
    messages: tuple[Message, ...] = ()


def _canonical(messages) -> tuple[Message, ...]:
    """Messages in a fixed order (by sender drone, then time, codec and fault): the same
    set of messages is one cache entry and one fusion order whatever the request order."""
    return tuple(sorted(messages, key=lambda m: (m.sender.drone, m.sender.t, m.codec,
                                                 str(m.fault))))


class Received(NamedTuple):
    """What ``fuse`` needs of one delivered message: the sender's features as received
    (1, K, Hs, Ws), the match index (1, Hs, Ws) int64 of each receiver cell, the match
    score and the no-match probability (1, Hs, Ws), and the sender's switch codes per
    local stage int64 (1, C, h, w) (None unless ``switches="peer"``)."""

    features: torch.Tensor
    index: torch.Tensor
    score: torch.Tensor
    nomatch: torch.Tensor
    codes: list | None = None


def fuse(model: MAIN, fa: torch.Tensor, own: list, received: list) -> tuple:
    """MAIN's fusion of what arrived at B receivers that each got the same number of
    messages (shared by the environment and the distributed swarm runtime, so both
    compute the same thing; every operation is per receiver, so a batch gives each
    receiver what it would get alone).

    fa: their features (B, K, Hs, Ws); own: their encoders' skips [(indices (B, C, h, w),
    size)]; received: a ``Received`` per message slot, batched over the receivers, in
    message order. Returns (fused features, skips for the decoder, the source of each
    receiver cell (B, Hs, Ws): 0 its own feature, j+1 message j's)."""
    aligned = [MAIN.gather(r.features, r.index) for r in received]

    def stacked():  # the peers' switches, gathered only if a cell is peer-fed
        codes = [MAIN.gather_codes(r.codes, r.index) for r in received]
        return [torch.stack([c[k] for c in codes], 1) for k in range(len(own))]

    f, skips, source = model.fuse(fa, own, aligned, [r.score for r in received],
                                  [r.nomatch for r in received], stacked)
    return f, skips, source


class PerceptionService:
    """Cached, batched MAIN for many agents. ``cache_mb`` bounds all cached results."""

    def __init__(self, model: MAIN, cache_mb: float = 256.0) -> None:
        if not isinstance(model, MAIN):
            raise TypeError(f"the environment needs a MAIN model, got {type(model).__name__}")
        self.model = model.eval()
        self.cache = ByteLRU(int(cache_mb * 2**20))
        self.counts = {"encoded": 0, "aligned": 0, "decoded": 0}
        self.store = None  # an AlignmentStore (precomputed alignments), read on LRU misses
        self.key_net = None  # a KeyNet: learned keys and queries instead of pooled keys
        # How messages that name a pose draw are aligned (a registered ``Aligner``,
        # env/aligner.py); the environment sets its configuration's.
        self.aligner: Aligner = Pose()
        self.send = "all"  # or "needed": a reply holds only the cells a request names
        self._window = None  # the windowed smoother's aligner, loaded when first needed
        # pose refinements fitted, kept, and peers refused as unconfirmed
        self.refinements = {"tried": 0, "kept": 0, "refused": 0}
        # a "pose" alignment also measures how far MAIN's features confirm it (what a
        # drone's feedback reports; pose+learned measures it anyway)
        self.confirm = False

    # ---------------------------------------------------------------- features
    @torch.no_grad()
    def features(self, keys: Sequence[FrameKey],
                 image_of: Callable[[FrameKey], np.ndarray]) -> list[torch.Tensor]:
        """Encoder outputs (K, Hs, Ws) of ``keys``; misses are encoded in one batch using
        ``image_of(key)`` -> uint8 (H, W, 3)."""
        out: dict = {}
        missing = []
        for k in dict.fromkeys(keys):
            hit = self.cache.get(("f", k))
            if hit is None:
                missing.append(k)
            else:
                out[k] = hit[0]
        if missing:
            imgs = np.stack([image_of(k) for k in missing])
            batch = torch.from_numpy(imgs).permute(0, 3, 1, 2).contiguous()
            f, skips = self.model.infer_encode(batch)
            self.counts["encoded"] += len(missing)
            for i, k in enumerate(missing):
                packed = tuple((switches.pack(idx[i]), tuple(size)) for idx, size in skips)
                entry = (f[i].clone(), packed)
                self.cache.put(("f", k), entry)
                out[k] = entry[0]
        return [out[k] for k in keys]

    def _skips(self, key: FrameKey, image_of) -> list:
        hit = self.cache.get(("f", key))
        if hit is None:
            self.features([key], image_of)
            hit = self.cache.get(("f", key))
            if hit is None:  # the cache is too small to hold even one entry
                return self._encode_skips(key, image_of)
        return [(switches.unpack(code), size) for code, size in hit[1]]

    def _codes(self, key: FrameKey, image_of) -> list[torch.Tensor]:
        """A sender's local-stage switch codes, per stage int64 (1, C, h, w) offsets 0..3."""
        hit = self.cache.get(("f", key))
        if hit is None:
            self.features([key], image_of)
            hit = self.cache.get(("f", key))
            if hit is None:
                return [switches.switch_codes(i[None], size) for i, size in
                        self._encode_skips(key, image_of)]
        return [torch.from_numpy(code).long()[None] for code, _ in hit[1]]

    @torch.no_grad()
    def _encode_skips(self, key, image_of) -> list:
        img = torch.from_numpy(image_of(key)[None]).permute(0, 3, 1, 2).contiguous()
        _, skips = self.model.infer_encode(img)
        return [(idx[0], size) for idx, size in skips]

    def keys(self, frames: Sequence[FrameKey], image_of: Callable[[FrameKey], np.ndarray],
             grid: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(keys, queries) float32 (len, D) of ``frames`` (``describe`` of their
        features), cached per frame."""
        out: dict = {}
        missing = []
        for k in dict.fromkeys(frames):
            hit = self.cache.get(("k", grid, k))
            if hit is None:
                missing.append(k)
            else:
                out[k] = hit
        if missing:
            keys, queries = self.describe(self.features(missing, image_of), grid)
            for k, key, query in zip(missing, keys, queries, strict=True):
                pair = np.stack([key, query])  # not a view of the batch (see segment)
                self.cache.put(("k", grid, k), pair)
                out[k] = pair
        both = np.stack([out[k] for k in frames])
        return both[:, 0], both[:, 1]

    @torch.no_grad()
    def describe(self, features: Sequence[torch.Tensor],
                 grid: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(keys, queries) float32 (len, D) of feature maps: without a key net the pooled
        key, which is also the drone's own query; with one, its learned key and query
        (one frame at a time, so a frame's key never depends on what it was batched
        with)."""
        if self.key_net is None:
            k = self.pooled_keys(features, grid)
            return k, k
        keys = [self.key_net.keys(f[None])[0] for f in features]
        queries = [self.key_net.queries(f[None])[0] for f in features]
        return torch.stack(keys).numpy(), torch.stack(queries).numpy()

    @staticmethod
    def pooled_keys(features: Sequence[torch.Tensor], grid: int = 1) -> np.ndarray:
        """Compact descriptors: each feature map average-pooled to ``grid`` x ``grid``,
        flattened: float32 (len, K * grid * grid)."""
        f = torch.stack(list(features))
        pooled = torch.nn.functional.adaptive_avg_pool2d(f, grid)
        return pooled.flatten(1).numpy().astype(np.float32)

    # ---------------------------------------------------------------- fusion
    @staticmethod
    def received(f: torch.Tensor, codec: str, fault) -> torch.Tensor:
        """A sender's features as they arrive: through the codec, then any injected
        fault."""
        g = apply_codec(f, codec)
        if fault == "nan":
            return torch.full_like(g, float("nan"))
        if fault == "zero":
            return torch.zeros_like(g)
        return g

    @staticmethod
    def needed(f: torch.Tensor, codec: str, fault, index: torch.Tensor, sent: torch.Tensor
               ) -> torch.Tensor:
        """What a ``send="needed"`` reply brings of a sender's features (K, Hs, Ws): the
        values at the sender cells ``index`` (Hs, Ws) of the receiver cells ``sent`` bool
        (Hs, Ws), through the codec as the (K, 1, M) map the reply carries, then any
        fault; nan at every other sender cell (nothing arrived there, and MAIN never
        selects a non-finite feature)."""
        k = f.shape[0]
        cells = index[sent]
        if cells.numel() == 0:
            return torch.full_like(f, float("nan"))
        values = f.reshape(k, -1)[:, cells]
        got = PerceptionService.received(values.reshape(k, 1, -1), codec, fault).reshape(k, -1)
        out = torch.full_like(f, float("nan")).reshape(k, -1)
        out[:, cells] = got
        return out.view_as(f)

    @torch.no_grad()
    def segment(self, jobs: Sequence[Job], image_of: Callable[[FrameKey], np.ndarray],
                sensor_of: Callable | None = None) -> list[np.ndarray]:
        """For each ``Job`` the fused segmentation, uint8 (H, W) class ids. A job with no
        messages gives the local-only output. ``sensor_of(key, pose draw)`` ->
        ``SensorRecord`` gives a registered swarm's on-board sensors, which align the
        messages that name a pose draw (``registered``).

        A message whose alignment matches none of the receiver's cells (a peer that sees
        none of them, a needed reply of no cell, a refused one) can feed no cell, so MAIN's
        selection and switches are the same without it: such messages are dropped before
        decoding, and jobs that then coincide are decoded once."""
        results: dict = {}
        todo = []
        for job in dict.fromkeys(Job(a, _canonical(msgs)) for a, msgs in jobs):
            hit = self.cache.get(("seg",) + job)
            if hit is None or (job.messages and self.cache.get(("used",) + job) is None):
                todo.append(job)
            else:
                results[job] = hit
        if todo:
            senders = [m.carried for _, msgs in todo for m in msgs]
            receivers = [a for a, _ in todo]
            feats = dict(zip(receivers + senders,
                             self.features(receivers + senders, image_of), strict=True))
            pairs = list(dict.fromkeys((a, m) for a, msgs in todo for m in msgs))
            matches = self.matches(pairs, feats, sensor_of)
            live = {p: bool(((matches[p].score > matches[p].nomatch)
                             & (matches[p].score > 0)).any()) for p in pairs}
            pruned = {job: Job(job.receiver, tuple(m for m in job.messages
                                                   if live[(job.receiver, m)]))
                      for job in todo}
            made = self._decode(list(dict.fromkeys(pruned.values())), feats, matches,
                                image_of)
            for job, core in pruned.items():
                pred, used = made.get(core) or (self.cache.get(("seg",) + core),
                                                self.cache.get(("used",) + core))
                full = np.zeros(len(job.messages), np.float32)
                kept = [k for k, m in enumerate(job.messages) if live[(job.receiver, m)]]
                full[kept] = used if used is not None else 0.0
                if job != core:
                    self.cache.put(("seg",) + job, pred)
                self.cache.put(("used",) + job, full)
                results[job] = pred
        return [results[Job(a, _canonical(msgs))] for a, msgs in jobs]

    def _decode(self, jobs: list, feats: dict, matches: dict, image_of) -> dict:
        """Fuse and decode ``jobs`` (canonical, pruned) not yet cached with what they need
        (``feats``, ``matches``), caching each segmentation and its feedback; returns
        {job: (segmentation, used shares)} of those it computed."""
        todo = [j for j in jobs if self.cache.get(("seg",) + j) is None
                or (j.messages and self.cache.get(("used",) + j) is None)]
        if not todo:
            return {}
        # Receivers with the same number of messages fuse in one batch; then one decoder
        # batch for all.
        groups: dict[int, list[Job]] = {}
        for job in todo:
            groups.setdefault(len(job.messages), []).append(job)
        todo = [job for group in groups.values() for job in group]
        fused, skips, used = [], [], {}
        for group in groups.values():
            f, s, source = self._fuse_group(group, feats, matches, image_of)
            fused.append(f)
            skips.append(s)
            used.update(self._keep_feedback(group, source))
        batched = [(torch.cat([s[i][0] for s in skips]), skips[0][i][1])
                   for i in range(len(skips[0]))]
        logits = self.model.infer_decode(torch.cat(fused), batched)
        self.counts["decoded"] += len(todo)
        preds = class_ids(logits).numpy()
        out = {}
        for job, pred in zip(todo, preds, strict=True):
            # A row of the batch would keep the whole batch alive while the cache counts
            # one row: own the copy, so the cache's bound is the memory's.
            out[job] = (pred.copy(), used[job])
            self.cache.put(("seg",) + job, out[job][0])
        return out

    def _keep_feedback(self, group: list, source: torch.Tensor) -> dict:
        """Cache what each receiver of ``group`` learns of its messages from its own
        fusion (``job_feedback``): the share of its cells MAIN fed from each; returns
        {job: shares}."""
        cells = source[0].numel()
        out = {}
        for job, src in zip(group, source, strict=True):
            counts = torch.bincount(src.flatten(), minlength=len(job.messages) + 1)
            out[job] = (counts[1:].double() / cells).numpy().astype(np.float32)
            self.cache.put(("used",) + job, out[job])
        return out

    def job_feedback(self, job: Job) -> np.ndarray | None:
        """float32 (len(messages), 3) in the job's canonical message order: what the
        receiver knows of each delivered message after fusing it, from its own
        computation alone: the share of its cells MAIN fed from it, the share of MAIN's
        windowed matches that confirm its alignment (nan where the alignment offers none:
        a ``send="needed"`` reply, or an unregistered one) and whether the refinement
        refused it (1) or not (0). None when the job's fusion is not cached (``segment``
        computes it)."""
        job = Job(job.receiver, _canonical(job.messages))
        used = self.cache.get(("used",) + job)
        if used is None:
            return None
        out = np.zeros((len(job.messages), 3), np.float32)
        out[:, 0] = used
        for k, m in enumerate(job.messages):
            conf = self.cache.get(("conf", job.receiver, m))
            out[k, 1:] = (np.nan, 0.0) if conf is None else conf
        return out

    def _fuse_group(self, group: list, feats: dict, matches: dict, image_of) -> tuple:
        """``fuse`` for receivers that each got the same number of messages."""
        peer = self.model.cfg.switches == "peer"
        received = []
        for j in range(len(group[0].messages)):
            slot = [(a, msgs[j]) for a, msgs in group]
            index, best, nomatch = (torch.stack([getattr(matches[p], f) for p in slot])
                                    for f in ("index", "score", "nomatch"))
            codes = None
            if peer:
                per = [self._codes(m.carried, image_of) for _, m in slot]
                codes = [torch.cat([c[k] for c in per]) for k in range(len(per[0]))]
            if self.send == "needed":
                sent = [(b > n) for b, n in zip(best, nomatch, strict=True)]
                arrived = torch.stack([self.needed(feats[m.carried], m.codec, m.fault, i, c)
                                       for (_, m), i, c in zip(slot, index, sent,
                                                               strict=True)])
            else:
                arrived = torch.stack([self.received(feats[m.carried], m.codec, m.fault)
                                       for _, m in slot])
            received.append(Received(arrived, index, best, nomatch, codes))
        own = [self._skips(a, image_of) for a, _ in group]
        own = [(torch.stack([o[k][0] for o in own]), own[0][k][1]) for k in range(len(own[0]))]
        fa = torch.stack([feats[a] for a, _ in group])
        return fuse(self.model, fa, own, received)

    def matches(self, pairs: list, feats: dict, sensor_of: Callable | None = None) -> dict:
        """Per (receiver key, Message) pair, MAIN's match of the receiver's cells into the
        sender's features as received: a ``Match`` (index int64 (Hs, Ws), match score,
        no-match probability); ``feats`` holds both frames' features. Cached, then read
        from the alignment store, then computed in one batch."""
        out, todo = {}, []
        for p in pairs:
            hit = self.cache.get(("m",) + p)
            receiver, message = p
            if hit is None and message.pose_draw is not None:
                hit = self.registered(receiver, message, sensor_of, feats)
                self.cache.put(("m",) + p, hit)
            if hit is None and self.store is not None and message.fault is None:
                stored = self.store.get(receiver, message.sender)
                if stored is not None:
                    hit = Match(stored.index.to(torch.int16), stored.score, stored.nomatch)
                    self.cache.put(("m",) + p, hit)
            if hit is None:
                todo.append(p)
            else:
                out[p] = hit
        if todo:
            fa = torch.stack([feats[a] for a, _ in todo])
            fb = torch.stack([self.received(feats[m.carried], m.codec, m.fault)
                              for _, m in todo])
            got = self.model.infer_match(fa, fb)
            self.counts["aligned"] += len(todo)
            for i, p in enumerate(todo):
                entry = Match(got.index[i].to(torch.int16), got.score[i].clone(),
                              got.nomatch[i].clone())
                self.cache.put(("m",) + p, entry)
                out[p] = entry
        return {p: Match(v.index.long(), v.score, v.nomatch) for p, v in out.items()}

    def registered(self, receiver: FrameKey, message: Message, sensor_of,
                   feats: dict) -> tuple:
        """The registered alignment of ``message``'s sender into ``receiver``'s grid
        (``models/registration.py``) under the message's pose draw, from the receiver's
        pose estimate and what the reply carries of the sender's geometry: the warp, and
        with ``send="needed"`` the sender's own warp of its whole depth map, kept on the
        cells of the receiver's dirt estimate (what its request asks for); with
        an aligner that ``reads_features`` (``pose+learned``) the warp redone from the
        receiver's pose as re-estimated by MAIN's features (``refine_pose``: windowed
        matches of the cells outside the receiver's own dirt estimate). As ``matches``
        keeps it: (index int16 (Hs, Ws), score, no-match float32). A cell where nothing
        landed keeps index 0 with score 0, so selection never takes it (as forced
        correspondences are clamped in ``MAIN.forward``)."""
        if sensor_of is None:
            raise RuntimeError("a registered message needs sensor_of (the drones' sensors)")
        rx = sensor_of(receiver, message.pose_draw)
        stride = cell_stride(rx.rgb.shape[0], self.model.grid)
        if self.send == "needed":
            # the sender warps with its own whole depth map and the request's pose (as
            # the request carries it), and answers only for the cells the request's mask
            # (the dirt estimate) names
            pose, K = as_sent(rx.pose, rx.K)
            al = warp(vouched(sensor_of(message.sender, message.pose_draw), stride), pose,
                      K, rx.rgb.shape[:2], stride)
            wanted = dirty_cells(rx, stride)
            return self._keep(Alignment(al.index,
                                        np.where(wanted, al.score, 0).astype(np.float32),
                                        np.where(wanted, al.nomatch, 1).astype(np.float32)))
        fa = fb = None
        if self.aligner.reads_features or self.confirm:
            fa = feats[receiver].numpy()
            fb = self.received(feats[message.carried], message.codec,
                               message.fault).numpy()
        sender = vouched(sensor_of(message.sender, message.pose_draw), stride)
        got, reg = self.align_reply(rx, received_geometry(sender), fa, fb, detail=True)
        self.cache.put(("conf", receiver, message),
                       (np.float32(reg.agreement), np.float32(reg.refused)))
        return got

    def align_reply(self, rx, geometry, fa: np.ndarray | None = None,
                    fb: np.ndarray | None = None, detail: bool = False):
        """The one registered alignment of a whole-map reply, in the environment and in
        a drone process alike: the receiver's own ``SensorRecord`` ``rx`` and what the
        reply carried of the sender's geometry (``received_geometry``), where the aligner
        reads them MAIN's features of both (``fa``, ``fb``: (K, Hs, Ws)); the
        refinement's outcome counted in ``refinements``. As ``_keep`` gives it (with
        ``detail``: and ``register``'s record, its confirmation and refusal)."""
        stride = cell_stride(rx.rgb.shape[0], self.model.grid)
        got = self.aligner.align(rx, geometry, stride, fa, fb, self.window())
        for k in ("tried", "kept", "refused"):
            self.refinements[k] += getattr(got, k)
        kept = self._keep(got.alignment)
        return (kept, got) if detail else kept

    def confirming(self) -> None:
        """From now on measure how far MAIN's features confirm every whole-map reply's
        alignment (``send="all"``; the feedback's ``confirmed``, which an outcome table
        holds); alignments cached without their confirmation are dropped."""
        if self.send == "all" and not self.confirm:
            self.confirm = True
            self.cache.clear()

    def window(self):
        """The shipped windowed smoother bound to this MAIN (``models/window.py``), loaded
        once, where the aligner uses it; else None."""
        if not self.aligner.needs_window:
            return None
        if self._window is None:
            from main_env.models.window import WindowAligner, load_window

            self._window = WindowAligner(load_window(), self.model.log_temperature)
        return self._window

    def _keep(self, al: Alignment) -> Match:
        self.counts["aligned"] += 1
        index = matched_index(al.index, self.model.no_match)
        return Match(torch.from_numpy(index.astype(np.int16)), torch.from_numpy(al.score),
                     torch.from_numpy(al.nomatch))

    def sent_cells(self, pairs: list, sensor_of) -> list[int]:
        """Per (receiver key, registered Message) pair, how many cells a ``send="needed"``
        reply carries (the receiver cells its alignment fills); alignments are cached as
        ``matches`` keeps them."""
        out = []
        for p in pairs:
            hit = self.cache.get(("m",) + p)
            if hit is None:
                hit = self.registered(p[0], p[1], sensor_of, {})
                self.cache.put(("m",) + p, hit)
            out.append(int((hit.score > hit.nomatch).sum()))
        return out
