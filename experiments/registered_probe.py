"""A quick look at a registered alignment: the degraded drone asks the coverage Oracle's
peer on the demo preset's test episodes, and the gain in its rectangle is averaged over
the steps that delivered a peer (a few minutes, against the hour of a full
``experiments/registered_sweep.sh`` row).

Usage: python experiments/registered_probe.py ALIGNMENT M,DEG [--seeds 2] [--send all]
       [--radius 8] [--refine pnp|window|pnp+window] [--episodes 1]

Prints one line: the alignment, the noise, the mean gain ± its standard error over the
degraded steps (as if independent), their count, the mean bytes of a delivered message
and the refinements (pose+learned). Episodes are drawn by ``reset(seed=s)``, s = 0..seeds-1,
then ``episodes - 1`` further resets each, at degradation pool 1 with 32-step windows.
"""

from __future__ import annotations

import argparse

import numpy as np

from main_env import swarm_perception_v0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("alignment", choices=["learned", "pose", "pose+learned"])
    ap.add_argument("noise", help="METRES,DEGREES (ignored for learned)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--send", default="all", choices=["all", "needed"])
    ap.add_argument("--radius", type=int, default=8)
    ap.add_argument("--refine", default="pnp", choices=["pnp", "window", "pnp+window"])
    ap.add_argument("--episodes", type=int, default=1, help="episodes per seed")
    args = ap.parse_args()
    noise = tuple(float(v) for v in args.noise.split(","))
    extra = {} if args.alignment == "learned" else {
        "alignment": args.alignment, "pose_noise": noise, "send": args.send,
        "window_radius": args.radius,
        **({"refine": args.refine} if args.alignment == "pose+learned" else {})}
    env = swarm_perception_v0.parallel_env(split="test", max_cycles=32, degradation_pool=1,
                                           **extra)
    gains, sizes = [], []
    for run in range(args.seeds * args.episodes):
        if run % args.episodes == 0:
            env.reset(seed=run // args.episodes)
        else:
            env.reset()
        while env.agents:
            cov = env.peer_coverage()
            acts = {}
            for i, a in enumerate(env.agents):
                act = np.zeros(env.n - 1, np.int64)
                if i in env.world.degraded and cov[i].max() > 0:
                    act[int(cov[i].argmax())] = 1
                acts[a] = act
            _, rew, _, _, infos = env.step(acts)
            for a in env.possible_agents:
                if env.privileged(a)["degraded"] and infos[a]["delivered"].any():
                    gains.append(100 * rew[a])
                    sizes.append(infos[a]["feature_bytes_received"])
    g = np.array(gains)
    print(f"{args.alignment} {noise} send={args.send} refine={args.refine}: oracle's peer "
          f"{g.mean():+.2f} ± "
          f"{g.std(ddof=1) / np.sqrt(len(g)):.2f} over {len(g)} degraded steps, "
          f"{np.mean(sizes):.0f} bytes per message, refinements {env.perception.refinements}")


if __name__ == "__main__":
    main()
