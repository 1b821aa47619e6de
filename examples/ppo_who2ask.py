"""Who-to-ask PPO in one file, CleanRL-style: plain torch, read top to bottom, one policy
shared by every drone, every hyperparameter a command-line flag, TensorBoard logging.

    main-env env precompute --outcomes --out runs/outcomes --split train,test
    python examples/ppo_who2ask.py --outcomes runs/outcomes --total-steps 2000000

Each drone sees its (possibly degraded) image, the peers' keys and its own, and asks any
subset of peers (one Bernoulli per peer bit); its reward is the mIoU gain of MAIN's fusion
over its local output (the environment's default). It trains on ``BatchedSwarm``: with an
outcome table every step is a lookup, without one MAIN runs. A drone's requests change
its reward now and nothing later (the episode is a recording), so the default discount
is 0: the value is the expected reward of the current view. The run ends with the metrics
of ``main-env policy eval`` on the test split (gain over the local output on degraded
drones, with its standard error; megabytes and links per agent-step; who accuracy; the
clean-ask rate) and writes them, the weights and the flags to ``--out``. With
``--select-split val`` the policy is scored on that held-out split every
``--select-every`` updates and the best-scoring update is the one evaluated and written
(at table speed PPO can fit a small training split; the demo preset's has 3 episodes).
``--alignment pose`` (or ``pose+learned``, with ``--pose-noise``, ``--send needed`` and
``--observe-poses``) trains on a registered swarm; its outcome table must be built with
the same flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.distributions import Bernoulli

from main_env.env.batched import BatchedSwarm
from policies.ppo import clipped_surrogate, gae


@dataclass
class Args:
    out: str = "runs/ppo_who2ask"  # weights, flags, metrics and TensorBoard logs
    data: str | None = None  # dataset folder (default: the demo preset)
    outcomes: str | None = None  # outcome table (default: live MAIN, slow)
    model: str | None = None  # MAIN checkpoint (default: the shipped one)
    seed: int = 1
    train_split: str = "train"
    eval_split: str = "test"
    copies: int = 16  # environment copies; one rollout slot per copy and drone
    total_steps: int = 200_000  # agent-steps to train for
    num_steps: int = 32  # steps per copy per rollout
    lr: float = 3e-4
    anneal_lr: bool = True
    gamma: float = 0.0  # requests change only the current reward
    gae_lambda: float = 0.95
    minibatches: int = 4
    epochs: int = 4
    clip: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    lambda_bytes: float = 0.0  # reward cost per megabyte received
    num_drones: int | None = None  # default: the dataset's
    degradation_pool: int = 8  # as the outcome table was built
    key_source: str = "pooled"  # pooled encoder features or learned keys (a key model)
    key_model: str | None = None  # with key_source learned (default: the shipped one)
    # A registered swarm (docs/environment.md): pose or pose+learned alignment, its pose
    # error "M,DEG" (default 0.2,0.2), whole maps or only the needed cells, and the
    # broadcast poses in the observation (this network does not read them)
    alignment: str = "learned"
    pose_noise: str | None = None
    send: str = "all"
    observe_poses: bool = False
    hidden: int = 64
    eval_episodes: int = 8  # per copy, on the test split
    select_split: str | None = None  # e.g. val: keep the update that scores best there
    select_every: int = 10  # updates between held-out scores (and after the last)
    select_episodes: int = 2  # per copy, on the select split
    threads: int = 2
    tensorboard: bool = True


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            kind = int if "int" in f.type else float if "float" in f.type else str
            parser.add_argument(flag, type=kind, default=f.default)
    return Args(**vars(parser.parse_args()))


def shrink(image: torch.Tensor) -> torch.Tensor:
    """uint8 (S, H, W, 3) -> float (S, 3, H/4, W/4) in [0, 1]: what the policy looks at,
    computed once per agent-step when it is collected (not again in every epoch)."""
    return nn.functional.avg_pool2d(image.permute(0, 3, 1, 2).float(), 4) / 255.0


class Agent(nn.Module):
    """Shared by every drone. A small CNN on the 4x-downsampled image (is my camera
    degraded, and where), a shared MLP per key, one logit per peer from [peer, peer x own,
    image, budget] (the same weights for every peer), a value from [own, mean peer,
    image]."""

    def __init__(self, key_dim: int, hidden: int) -> None:
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 16, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(), nn.AdaptiveMaxPool2d(1), nn.Flatten())
        self.key = nn.Sequential(nn.LayerNorm(key_dim), nn.Linear(key_dim, hidden), nn.ReLU())
        self.actor = nn.Sequential(nn.Linear(2 * hidden + 33, hidden), nn.ReLU(),
                                   nn.Linear(hidden, 1))
        self.critic = nn.Sequential(nn.Linear(2 * hidden + 32, hidden), nn.ReLU(),
                                    nn.Linear(hidden, 1))

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """obs: image as ``shrink`` makes it, peer_keys (S, P, D), own_key (S, D), budget
        (S, 1). Returns the request logits (S, P) and the value (S,)."""
        img = self.cnn(obs["image"])
        own = self.key(obs["own_key"])
        peers = self.key(obs["peer_keys"])
        p = peers.shape[1]
        per_peer = torch.cat([peers, peers * own[:, None],
                              img[:, None].expand(-1, p, -1),
                              obs["budget"][:, None].expand(-1, p, -1)], -1)
        logits = self.actor(per_peer)[..., 0]
        value = self.critic(torch.cat([own, peers.mean(1), img], -1))[:, 0]
        return logits, value


def to_torch(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """Arrays (copies, N, ...) -> tensors (copies * N, ...): one row per drone slot, the
    image shrunk."""
    out = {k: torch.from_numpy(np.ascontiguousarray(v.reshape(-1, *v.shape[2:])))
           for k, v in obs.items()}
    out["image"] = shrink(out["image"])
    return out


def evaluate(agent: Agent, args: Args, copies: int, split: str | None = None,
             episodes: int | None = None) -> dict:
    """``policy eval``'s metrics of the deterministic policy (ask where p > 0.5) on the
    evaluation split (or ``split``): ``eval_episodes`` (or ``episodes``) whole episodes per
    copy, with the mean reward per agent-step (what PPO maximises)."""
    env = BatchedSwarm(copies, seed=10_000 + args.seed, split=split or args.eval_split,
                       random_start=False,
                       **env_config(args))
    obs = env.reset()
    gains, rx, links, who, clean_ask, all_miou, reward = [], [], [], [], [], [], []
    finished = np.zeros(copies, int)
    while finished.min() < (episodes or args.eval_episodes):
        with torch.no_grad():
            logits, _ = agent(to_torch(obs))
        act = (logits > 0).numpy().astype(np.int64).reshape(copies, env.n, env.n - 1)
        obs, rew, _, _, info = env.step(act)
        reward += list(rew.ravel())
        truth = env.privileged  # the evaluator's ground truth, never the agent's input
        deg = truth["degraded"]
        gains += list(100 * (info["miou_degraded_region"][deg]
                             - info["miou_degraded_region_local"][deg]))
        rx += list(info["bytes_received"].ravel())
        links += list(info["delivered"].sum(-1).ravel())
        all_miou += list(100 * info["miou"].ravel())
        hit = (info["requested"] & truth["oracle_peers"]).any(-1)
        has_oracle = truth["oracle_peers"].any(-1) & deg
        who += list(hit[has_oracle])
        clean_ask += list(info["requested"].any(-1)[~deg])
        finished += info["done"]
    g = np.asarray(gains)
    return {"gain_degraded": float(g.mean()), "gain_degraded_se": float(g.std(ddof=1)
                                                                        / np.sqrt(len(g))),
            "degraded_agent_steps": len(g), "miou_all": float(np.mean(all_miou)),
            "reward_per_agent_step": float(np.mean(reward)),
            "mb_per_agent_step": float(np.mean(rx) / 1e6),
            "links_per_agent_step": float(np.mean(links)),
            "who_accuracy": 100 * float(np.mean(who)) if who else float("nan"),
            "clean_ask_rate": 100 * float(np.mean(clean_ask)) if clean_ask else float("nan")}


def env_config(args: Args) -> dict:
    return {"data": args.data, "model": args.model, "outcomes": args.outcomes,
            "lambda_bytes": args.lambda_bytes, "num_drones": args.num_drones,
            "degradation_pool": args.degradation_pool, "key_source": args.key_source,
            "key_model": args.key_model, "alignment": args.alignment, "send": args.send,
            "observe_poses": args.observe_poses,
            "pose_noise": None if args.pose_noise is None
            else tuple(float(v) for v in args.pose_noise.split(","))}


def ppo_update(agent: Agent, optimizer, args: Args, obs: dict, act: torch.Tensor,
               logp_old: torch.Tensor, adv: torch.Tensor, ret: torch.Tensor) -> tuple:
    """``args.epochs`` passes of clipped PPO over one rollout's batch (flattened over
    steps and slots), in ``args.minibatches`` minibatches; the last minibatch's (policy
    loss, value loss, entropy)."""
    batch = len(adv)
    size = batch // args.minibatches
    for _ in range(args.epochs):
        order = torch.randperm(batch)
        for lo in range(0, batch, size):
            idx = order[lo:lo + size]
            logits, value = agent({k: v[idx] for k, v in obs.items()})
            dist = Bernoulli(logits=logits)
            ratio = (dist.log_prob(act[idx]).sum(-1) - logp_old[idx]).exp()
            a = adv[idx]
            a = (a - a.mean()) / (a.std() + 1e-8)
            pg_loss = clipped_surrogate(ratio, a, args.clip)
            v_loss = 0.5 * ((value - ret[idx]) ** 2).mean()
            entropy = dist.entropy().sum(-1).mean()
            loss = pg_loss + args.vf_coef * v_loss - args.ent_coef * entropy
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
    return pg_loss, v_loss, entropy


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    writer = None
    if args.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
        writer.add_text("flags", json.dumps(dataclasses.asdict(args), indent=1))

    env = BatchedSwarm(args.copies, seed=args.seed, split=args.train_split,
                       **env_config(args))
    n = env.n
    slots = args.copies * n
    key_dim = env.observation_space["own_key"].shape[0]
    agent = Agent(key_dim, args.hidden)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)

    batch = args.num_steps * slots
    updates = max(1, args.total_steps // batch)
    obs = env.reset()
    store_obs = {k: torch.zeros((args.num_steps, *v.shape)) for k, v in to_torch(obs).items()}
    actions = torch.zeros((args.num_steps, slots, n - 1))
    logprobs = torch.zeros((args.num_steps, slots))
    rewards = torch.zeros((args.num_steps, slots))
    dones = torch.zeros((args.num_steps, slots))
    values = torch.zeros((args.num_steps, slots))
    start = time.time()
    step = 0
    best, history = None, []  # held-out selection: (score, update, step, weights)
    for update in range(1, updates + 1):
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = args.lr * (1.0 - (update - 1.0) / updates)
        # ---- rollout
        for s in range(args.num_steps):
            o = to_torch(obs)
            for k, v in o.items():
                store_obs[k][s] = v
            with torch.no_grad():
                logits, value = agent(o)
            dist = Bernoulli(logits=logits)
            act = dist.sample()
            actions[s], logprobs[s], values[s] = act, dist.log_prob(act).sum(-1), value
            obs, rew, term, trunc, info = env.step(
                act.numpy().astype(np.int64).reshape(args.copies, n, n - 1))
            rewards[s] = torch.from_numpy(rew.reshape(-1)).float()
            dones[s] = torch.from_numpy((term | trunc).reshape(-1)).float()
            step += slots
        # ---- advantages (GAE; a truncated episode bootstraps on the value of its last
        # observation, which with gamma = 0 does not matter)
        with torch.no_grad():
            _, next_value = agent(to_torch(obs))
        adv, returns = gae(rewards, values, args.gamma, args.gae_lambda, dones, next_value)
        # ---- update
        flat = {k: v.reshape(batch, *v.shape[2:]) for k, v in store_obs.items()}
        pg_loss, v_loss, entropy = ppo_update(
            agent, optimizer, args, flat, actions.reshape(batch, n - 1),
            logprobs.reshape(batch), adv.reshape(batch), returns.reshape(batch))
        sps = step / (time.time() - start)
        if writer is not None:
            writer.add_scalar("charts/mean_reward", rewards.mean().item(), step)
            writer.add_scalar("charts/asks_per_agent_step", actions.sum(-1).mean().item(), step)
            writer.add_scalar("losses/policy", pg_loss.item(), step)
            writer.add_scalar("losses/value", v_loss.item(), step)
            writer.add_scalar("losses/entropy", entropy.item(), step)
            writer.add_scalar("charts/agent_steps_per_second", sps, step)
        print(f"update {update}/{updates}  agent-steps {step}  reward "
              f"{rewards.mean().item():+.4f}  asks {actions.sum(-1).mean().item():.2f}  "
              f"{sps:.0f} agent-steps/s", flush=True)
        if args.select_split and (update % args.select_every == 0 or update == updates):
            held = evaluate(agent, args, min(args.copies, 8), args.select_split,
                            args.select_episodes)
            history.append({"update": update, "agent_steps": step, **held})
            if writer is not None:
                writer.add_scalar(f"{args.select_split}/reward",
                                  held["reward_per_agent_step"], step)
            if best is None or held["reward_per_agent_step"] > best[0]:
                best = (held["reward_per_agent_step"], update, step,
                        {k: v.clone() for k, v in agent.state_dict().items()})
            print(f"  {args.select_split}: reward {held['reward_per_agent_step']:+.4f}  "
                  f"gain {held['gain_degraded']:+.2f}  (best at update {best[1]})",
                  flush=True)

    if best is not None:  # the update that did best on the held-out split
        agent.load_state_dict(best[3])
    metrics = evaluate(agent, args, min(args.copies, 8))
    if best is not None:
        metrics.update(selected_update=best[1], selected_agent_steps=best[2],
                       selection=history)
    metrics.update(agent_steps=step, seconds=time.time() - start,
                   agent_steps_per_second=step / (time.time() - start),
                   table_lookups=env.lookups, live_steps=env.live_steps)
    from safetensors.torch import save_model

    save_model(agent, str(out / "agent.safetensors"))
    (out / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=1) + "\n")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    if writer is not None:
        for k, v in metrics.items():
            if isinstance(v, (int, float)):
                writer.add_scalar(f"eval/{k}", v, step)
        writer.close()
    print(json.dumps(metrics, indent=1))
    return metrics


if __name__ == "__main__":
    main(parse_args())
