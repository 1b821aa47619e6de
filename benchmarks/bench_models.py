"""MAIN speed: encode, align and decode for one six-drone timestep, lite and full.

A timestep is what the environment computes when every drone asks every peer: 6 encodes
(one batch), all 30 ordered alignments (one batch of 30 pairs: distance volume, softmax,
smoothing network, argmax sampling), the per-cell selection, and 6 decodes. FLOPs per
stage come from torch's FlopCounterMode; GFLOP/s is FLOPs over the measured time.
"""

from __future__ import annotations

import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from main_env.models.main import MAIN, MainConfig
from main_env.models.variants import build_model


def _time(fn, repeats: int) -> float:
    fn()  # warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


@torch.no_grad()
def bench_timestep(size: str, drones: int = 6, repeats: int = 5,
                   smoother: str = "compact") -> dict:
    torch.manual_seed(0)
    model: MAIN = build_model("main", size, main_config=MainConfig(smoother=smoother)).eval()
    images = torch.randint(0, 256, (drones, 3, 128, 128), dtype=torch.uint8)
    pairs = [(a, b) for a in range(drones) for b in range(drones) if a != b]
    ia = torch.tensor([a for a, _ in pairs])
    ib = torch.tensor([b for _, b in pairs])
    f, skips = model.encode(images)

    def encode():
        return model.encode(images)

    def align():
        return model.align(f[ia], f[ib], with_logits=False)

    aligned, best, nomatch, _ = model.align(f[ia], f[ib], with_logits=False)

    def select():
        out, src = [], []
        for a in range(drones):
            rows = (ia == a).nonzero().flatten()
            fused, source = MAIN.select(f[a:a + 1], [aligned[r:r + 1] for r in rows],
                                        [best[r:r + 1] for r in rows],
                                        [nomatch[r:r + 1] for r in rows])
            out.append(fused)
            src.append(source)
        return torch.cat(out), torch.cat(src)

    fused, source = select()

    def decode():
        return model.decode(fused, skips)

    stages = {"encode": encode, "align": align, "select": select, "decode": decode}
    out = {"size": size, "smoother": smoother, "threads": torch.get_num_threads(),
           "pairs": len(pairs)}
    total = 0.0
    for name, fn in stages.items():
        sec = _time(fn, repeats)
        flops = _flops(fn)
        total += sec
        out[name] = {"ms": 1000 * sec, "gflop": flops / 1e9,
                     "gflop_per_s": flops / 1e9 / sec if sec > 0 else 0.0}
    out["align_ms_per_pair"] = out["align"]["ms"] / len(pairs)
    out["timestep_ms"] = 1000 * total
    return out


def run(quick: bool = False) -> dict:
    """The compact smoother (the default) at both sizes, and the dense layout at lite
    size in the same run, for the ratio."""
    res = {"lite": bench_timestep("lite", repeats=2 if quick else 5)}
    res["lite-dense"] = bench_timestep("lite", repeats=2 if quick else 5, smoother="dense")
    if not quick:
        res["full"] = bench_timestep("full", repeats=2)
    res["compact_speedup_lite"] = res["lite-dense"]["timestep_ms"] / res["lite"]["timestep_ms"]
    return res


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))


def summary(res: dict) -> list[str]:
    rows = []
    for size, r in res.items():
        if not isinstance(r, dict):
            continue
        stages = ", ".join(f"{k} {r[k]['ms']:.1f} ms ({r[k]['gflop']:.2f} GFLOP, "
                           f"{r[k]['gflop_per_s']:.0f} GFLOP/s)"
                           for k in ("encode", "align", "select", "decode"))
        rows.append(f"| MAIN {size}, one 6-drone timestep (6 encodes, 30 alignments, 6 "
                    f"decodes), {r['threads']} threads | {r['timestep_ms']:.0f} ms: {stages} |")
    if "compact_speedup_lite" in res:
        rows.append(f"| lite timestep, dense / compact smoother, same run | "
                    f"{res['compact_speedup_lite']:.2f}x |")
    return rows
