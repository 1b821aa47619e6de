"""Communication policies, the SB3 adapter (and the SuperSuit route), policy checkpoints
and the IoU-vs-bandwidth evaluation, on the tiny dataset with a small random MAIN."""

from __future__ import annotations

import json

import numpy as np
import pytest

from main_env import swarm_perception_v0 as sp
from main_env.errors import CheckpointError, ConfigError
from policies.base import AgentView, policy_actions, reset_policy, to_env_action
from policies.evaluate import evaluate_policies, run_episodes
from policies.registry import make_policy


@pytest.fixture
def cfg(tiny, model):
    return {"data": tiny, "model": model, "num_drones": 3, "split": "test"}


def test_baselines_do_what_they_say(cfg):
    env = sp.parallel_env(**cfg)
    res = {n: run_episodes(make_policy(n, env), env, episodes=1, seed=0)
           for n in ("nocomm", "allcomm", "random1", "oracle")}
    assert res["nocomm"]["links_per_agent_step"] == 0 and res["nocomm"]["gain_degraded"] == 0
    assert res["allcomm"]["links_per_agent_step"] == 2
    assert res["random1"]["links_per_agent_step"] == 1
    assert res["oracle"]["clean_ask_rate"] == 0 and res["oracle"]["who_accuracy"] == 100
    assert res["allcomm"]["clean_ask_rate"] == 100
    assert res["nocomm"]["mb_per_agent_step"] < res["random1"]["mb_per_agent_step"] \
        < res["allcomm"]["mb_per_agent_step"]
    with pytest.raises(ConfigError, match="known: nocomm, allcomm"):
        make_policy("everyone")


def test_best_subset_is_the_per_step_upper_bound(cfg):
    env = sp.parallel_env(**cfg, degraded_agents=1, lambda_bytes=0.5)
    obs, _ = env.reset(seed=1)
    best = make_policy("bestsubset", env)
    reset_policy(best, env)
    chosen = policy_actions(best, obs)
    subsets = [(), (0,), (1,), (0, 1)]
    table = env.subset_rewards(list(obs), subsets)
    _, rew, _, _, _ = env.step(chosen)
    for a in obs:
        assert rew[a] == pytest.approx(table[a].max())  # what it predicted is what it got
        assert rew[a] >= table[a][0] - 1e-12  # never worse than asking nobody
    single = sp.parallel_env(**cfg, single_request=True)
    assert to_env_action(single, np.array([0, 1])) == 2
    assert to_env_action(single, np.array([0, 0])) == 0


def test_vec_env_seeds_copies_truncates_and_masks(cfg):
    from sb3_contrib.common.maskable.utils import get_action_masks

    from main_env.wrappers.sb3 import SwarmVecEnv

    venv = SwarmVecEnv({**cfg, "max_cycles": 3, "bandwidth_budget": 300.0}, copies=2,
                       seed=4)
    obs = venv.reset()
    assert obs["image"].shape == (6, *venv.observation_space["image"].shape)
    a, b = venv.envs
    assert (a.world.episode_index, a.world.t0, sorted(a.world.degraded)) != (
        b.world.episode_index, b.world.t0, sorted(b.world.degraded)) \
        or not np.array_equal(obs["image"][:3], obs["image"][3:])
    masks = get_action_masks(venv)  # what MaskablePPO calls
    assert masks.shape == (6, 4) and not masks[:, 1::2].any()  # 300 B carries no features
    for _ in range(3):
        venv.step_async(np.ones((6, 2), np.int64))
        obs, rew, done, infos = venv.step_wait()
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all("terminal_observation" in i for i in infos)
    assert obs["image"].shape[0] == 6 and rew.dtype == np.float32


def test_vec_env_pools_images_once_for_the_policy(cfg):
    from main_env.wrappers.sb3 import SwarmVecEnv
    from main_env.wrappers.views import downsample_image

    full = SwarmVecEnv({**cfg, "max_cycles": 2}, copies=2, seed=4)
    pooled = SwarmVecEnv({**cfg, "max_cycles": 2}, copies=2, seed=4, image_downsample=4)
    h, w, c = full.observation_space["image"].shape
    assert pooled.observation_space["image"].shape == (h // 4, w // 4, c)
    a, b = full.reset(), pooled.reset()
    # each 4 x 4 block's rounded mean, every other key untouched
    blocks = a["image"].reshape(6, h // 4, 4, w // 4, 4, c).astype(float).mean((2, 4))
    assert np.array_equal(b["image"], np.floor(blocks + 0.5).astype(np.uint8))
    assert all(np.array_equal(a[k], b[k]) for k in a if k != "image")
    for _ in range(2):  # through an autoreset: the terminal observation is pooled too
        for v in (full, pooled):
            v.step_async(np.ones((6, 2), np.int64))
        (a, _, _, ia), (b, _, _, ib) = full.step_wait(), pooled.step_wait()
    assert np.array_equal(b["image"], downsample_image(a["image"], 4))
    assert np.array_equal(ib[0]["terminal_observation"]["image"],
                          downsample_image(ia[0]["terminal_observation"]["image"], 4))
    with pytest.raises(ConfigError, match="image_downsample 3 does not divide"):
        SwarmVecEnv(cfg, copies=1, image_downsample=3)


def test_vec_env_decodes_every_copy_in_one_batch(cfg, monkeypatch):
    from main_env.wrappers.sb3 import SwarmVecEnv

    venv = SwarmVecEnv(cfg, copies=2, seed=0)
    venv.reset()
    shared = venv.envs[0].perception
    assert venv.envs[1].perception is shared
    decoded = []
    segment = shared.segment

    def spy(jobs, image_of, *sensors):
        before = shared.counts["decoded"]
        out = segment(jobs, image_of, *sensors)
        decoded.append(shared.counts["decoded"] - before)
        return out

    monkeypatch.setattr(shared, "segment", spy)
    venv.step_async(np.ones((6, 2), np.int64))
    venv.step_wait()
    # both copies' fused and local-only jobs in the first call; the copies' own scoring
    # then finds them cached
    assert decoded[0] > 6 and sum(decoded[1:]) == 0


def test_ppo_trains_saves_and_loads_safely(cfg, tmp_path, monkeypatch):
    import tempfile

    from policies.sb3 import load_policy
    from policies.train import PPOConfig, train_ppo

    small = {k: v for k, v in cfg.items() if k != "split"}
    pc = PPOConfig(timesteps=96, copies=2, n_steps=8, batch_size=48, n_epochs=1,
                   save_every=48, env={**small, "split": "train", "max_cycles": 4})
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # where SB3's default logger writes
    out = train_ppo(pc, tmp_path / "run", progress=False)
    assert not list(tmp.glob("SB3-*"))  # two learn() chunks, no empty SB3-<timestamp> folder
    doc = json.loads((out / "run.json").read_text())
    assert doc["timesteps"] >= 96
    env = sp.parallel_env(**cfg)
    policy, meta = load_policy(out, env)
    assert meta["layout"]["num_drones"] == 3
    # trained on images pooled 4 x 4 (the default), and it says so
    side = env.observation_space("drone_0")["image"].shape[0]
    assert meta["image_downsample"] == 4 == side // policy.observation_space["image"].shape[0]
    res = run_episodes(make_policy(f"ppo:{out}"), env, episodes=1, seed=0)
    assert res["agent_steps"] > 0
    # Resuming a finished run does nothing; another config is refused.
    train_ppo(pc, out, progress=False)
    with pytest.raises(CheckpointError, match="another config"):
        train_ppo(PPOConfig(**{**pc.__dict__, "lr": 1e-2}), out, progress=False)
    with pytest.raises(CheckpointError, match="trained for"):
        load_policy(out, sp.parallel_env(**{**cfg, "num_drones": 2}))
    with pytest.raises(CheckpointError, match="no main-env policy"):
        load_policy(tmp_path, env)
    # A time limit stops within the chunk (here at its first step), and what was learnt is
    # checkpointed and resumable.
    long = PPOConfig(**{**pc.__dict__, "timesteps": 960, "save_every": 960})
    short = train_ppo(long, tmp_path / "short", progress=False, max_seconds=0)
    assert 0 < json.loads((short / "run.json").read_text())["timesteps"] < 48
    assert load_policy(short, env)[1]["timesteps"] < 48
    # A torn weights file is named as such, by the checksum its JSON records.
    weights = out / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="policy.safetensors fails its checksum"):
        load_policy(out, env)


@pytest.mark.slow  # (kept out of the quick suite)
def test_ppo_keeps_the_checkpoint_best_on_the_held_out_split(cfg, tmp_path):
    from policies.sb3 import load_policy
    from policies.train import PPOConfig, _score_checkpoint, train_ppo

    small = {k: v for k, v in cfg.items() if k != "split"}
    pc = PPOConfig(timesteps=144, copies=2, n_steps=8, batch_size=48, n_epochs=1,
                   save_every=48, lr=3e-2, env={**small, "split": "train", "max_cycles": 4},
                   select_split="val", select_seeds=2, select_episodes=1)
    out = train_ppo(pc, tmp_path / "run", progress=False)
    sel = json.loads((out / "selection.json").read_text())
    steps = [h["timesteps"] for h in sel["history"]]
    assert steps == sorted(steps) and len(steps) == 3  # one score per checkpoint
    assert sel["best"] == max(sel["history"], key=lambda h: h["reward"])
    val = sp.parallel_env(**{**small, "split": "val", "max_cycles": 4})
    _, meta = load_policy(out / "best", val)
    assert meta["timesteps"] == sel["best"]["timesteps"]
    again = _score_checkpoint(pc, out / "best", val)  # the kept weights are the scored ones
    assert again["reward"] == pytest.approx(sel["best"]["reward"], abs=1e-12)
    train_ppo(PPOConfig(**{**pc.__dict__, "timesteps": 192}), out, progress=False)
    assert len(json.loads((out / "selection.json").read_text())["history"]) == 4  # resumed
    with pytest.raises(CheckpointError, match="select_seeds"):
        train_ppo(PPOConfig(**{**pc.__dict__, "select_seeds": 3}), out, progress=False)
    with pytest.raises(ConfigError, match="training split"):
        PPOConfig(**{**pc.__dict__, "select_split": "train"})


def test_supersuit_route_works_with_sb3(cfg):
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO

    env = sp.parallel_env(**{**cfg, "max_cycles": 4})
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = ss.concat_vec_envs_v1(venv, 1, num_cpus=0, base_class="stable_baselines3")
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class Recorded(VecEnvWrapper):  # the rewards the route hands PPO, as they come
        def __init__(self, inner):
            super().__init__(inner)
            self.seen = []

        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, rew, done, info = self.venv.step_wait()
            self.seen.append(np.array(rew))
            return obs, rew, done, info

    venv = Recorded(venv)
    # No seed=: SuperSuit's ConcatVecEnv has no seed(), which SB3 calls when given one
    # (docs/policies.md); its copies also share one RNG, which SwarmVecEnv fixes.
    model = PPO("MultiInputPolicy", venv, n_steps=8, batch_size=24, n_epochs=1,
                device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(24)
    # the route trains: rollouts were collected from the environment and PPO updated on them
    assert model.num_timesteps >= 24 and model.rollout_buffer.full
    # PPO trained on the environment's rewards of its last rollout, unchanged (SuperSuit
    # never sets TimeLimit.truncated, so SB3 bootstraps nothing into them)
    assert np.array_equal(model.rollout_buffer.rewards, np.stack(venv.seen[-8:]))
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(),
                                                     strict=True))


def test_evaluation_writes_results_and_pareto(cfg, tmp_path):
    doc = evaluate_policies(["nocomm", "allcomm"], cfg, budgets=[None, 20_000.0],
                            episodes=1, seeds=(0, 1), out=tmp_path, progress=False)
    assert len(doc["rows"]) == 4
    capped = [r for r in doc["rows"] if r["policy"] == "allcomm" and r["budget_bytes"]]
    free = [r for r in doc["rows"] if r["policy"] == "allcomm" and not r["budget_bytes"]]
    assert capped[0]["links_per_agent_step"] < free[0]["links_per_agent_step"]
    assert (tmp_path / "pareto.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "results.csv").read_text().startswith("policy,budget_bytes")
    # Standard errors over the degraded agent-steps of both seeds, and the size said.
    from policies.evaluate import markdown

    row = free[0]
    runs = [run_episodes(make_policy("allcomm"), sp.parallel_env(**cfg), 1, s)["gain_values"]
            for s in (0, 1)]
    gains = np.concatenate(runs)
    assert row["degraded_agent_steps"] == len(gains) > 1
    assert row["gain_degraded_se_steps"] == pytest.approx(gains.std(ddof=1)
                                                          / np.sqrt(len(gains)))
    # The headline error treats each episode run as one sample (equal-length runs here:
    # the standard error of the two runs' means).
    assert len(runs[0]) == len(runs[1]) and row["episode_runs"] == 2
    means = np.array([r.mean() for r in runs])
    assert row["gain_degraded_se"] == pytest.approx(means.std(ddof=1) / np.sqrt(2))
    # per step of the window: one degraded agent-step of each run, the runs' mean there
    by_step = row["gain_by_step"]
    assert [s["step"] for s in by_step] == list(range(len(runs[0])))
    assert all(s["degraded_agent_steps"] == 2 for s in by_step)
    assert by_step[1]["gain"] == pytest.approx((runs[0][1] + runs[1][1]) / 2)
    assert np.mean([s["gain"] for s in by_step]) == pytest.approx(row["gain_degraded"])
    text = markdown(doc)
    assert text.startswith(f"2 seed(s) x 1 test episode(s), full episodes; "
                           f"{len(gains)} degraded agent-steps per policy")
    assert "standard error over episode runs" in text
    assert f"{row['gain_degraded']:.2f} ± {row['gain_degraded_se']:.2f}" in text
    # each run's degradation kind, the one the world drew for its degraded drone
    env = sp.parallel_env(**cfg)
    env.reset(seed=1000)
    w = env.world
    (d, v), = w.variant.items()
    assert row["degradation_per_run"][1] == w.pool_kind(d, v) == "noise"
    assert len(row["degradation_per_run"]) == row["episode_runs"]


def test_policy_plot_puts_several_evaluations_on_one_figure(cfg, tmp_path, capsys):
    from main_env.cli import main
    from policies.evaluate import run_labels

    doc = evaluate_policies(["nocomm", "oracle"], cfg, budgets=[None], episodes=1, seeds=(0,),
                            out=tmp_path / "all", progress=False)
    # The same rows as if measured with send="needed": the label names what differs.
    needed = json.loads(json.dumps(doc))
    needed["env_config"]["send"] = "needed"
    (tmp_path / "needed").mkdir()
    (tmp_path / "needed" / "results.json").write_text(json.dumps(needed))
    assert run_labels([doc, needed]) == ["send=all", "send=needed"]
    assert run_labels([doc]) == [""]
    fig = tmp_path / "figs" / "pareto.png"
    runs = [str(tmp_path / "all"), str(tmp_path / "needed" / "results.json")]
    assert main(["policy", "plot", *runs, "--out", str(fig)]) == 0
    text = capsys.readouterr().out
    assert "## send=all" in text and "## send=needed" in text and "| oracle |" in text
    assert fig.read_bytes()[:4] == b"\x89PNG"
    assert main(["policy", "plot", *runs, "--alias", "oracle=the oracle", "--out",
                 str(tmp_path / "alias.png")]) == 0
    text = capsys.readouterr().out
    assert "| the oracle |" in text and "| oracle |" not in text
    # Runs sharing a label are one series: the same figure as the runs merged.
    from policies.evaluate import pareto_png

    half = [{**doc, "rows": doc["rows"][:1]}, {**doc, "rows": doc["rows"][1:]}]
    assert pareto_png(half, ["a", "a"]) == pareto_png([doc], ["a"])
    # Bad input: named, and the figure already written is kept.
    before = fig.read_bytes()
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "other.json").write_text('{"seeds": [0]}')
    (tmp_path / "table.json").write_text(json.dumps(
        {**doc, "rows": [{"policy": "oracle", "gain_degraded": 1.0}]}))
    (tmp_path / "bare.json").write_text(json.dumps({"rows": doc["rows"]}))
    for extra, words in ((["--labels", "a"], "1 labels for 2 results"),
                         (["--alias", "oracle"], "expected NAME=SHOWN"),
                         ([str(tmp_path / "none")], "no such results file"),
                         ([str(tmp_path / "bad.json")], "not JSON"),
                         ([str(tmp_path / "other.json")], "no 'rows' list"),
                         ([str(tmp_path / "table.json")], "lacks miou_degraded"),
                         ([str(tmp_path / "bare.json")], "no seeds, episodes_per_seed")):
        assert main(["policy", "plot", *runs, *extra, "--out", str(fig)]) == 2
        assert words in capsys.readouterr().err
    assert main(["policy", "plot", *runs, "--out", str(tmp_path / "p.svg")]) == 2
    assert "expected a .png" in capsys.readouterr().err
    assert fig.read_bytes() == before


def test_handshake_learns_from_oracle_labels_and_checks_its_layout(cfg, tmp_path):
    from policies.handshake import HandshakeConfig, train_handshake

    train_env = sp.parallel_env(**{**cfg, "split": "train", "lambda_bytes": 0.01})
    fit = train_handshake(train_env, HandshakeConfig(episodes=3, epochs=50,
                                                     calibrate_episodes=1),
                          tmp_path / "hs", progress=False)
    assert fit["samples"] > 0 and 0 <= fit["train_accuracy"] <= 1
    meta = json.loads((tmp_path / "hs" / "handshake.json").read_text())
    table = meta["calibration"]["table"]
    assert meta["rule"] == fit["rule"] and len(table) == 15
    assert max(r["reward"] for r in table) == next(
        r["reward"] for r in table if (r["threshold"], r["relative"]) ==
        (meta["rule"]["threshold"], meta["rule"]["relative"]))
    # The calibration's figures are what stepping the environment with that rule gives on
    # the same held-out episode (subset_rewards agrees with step).
    from policies.handshake import CALIBRATION_SEED

    for row in (table[0], table[-1]):
        policy = make_policy(f"handshake:{tmp_path / 'hs'}")
        policy.threshold, policy.relative = row["threshold"], row["relative"]
        obs, _ = train_env.reset(seed=CALIBRATION_SEED)
        policy.reset(train_env)
        total = links = steps = 0
        while train_env.agents:
            bits = policy.act_all(obs)
            obs, rewards, _, _, infos = train_env.step(bits)
            total += sum(rewards.values())
            links += sum(i["requested"].sum() for i in infos.values())
            steps += len(rewards)
        assert total / steps == pytest.approx(row["reward"], abs=1e-9)
        assert links / steps == pytest.approx(row["links_per_agent_step"])
    # The policy acts by the stored rule.
    import torch

    from policies.handshake import choose

    env = sp.parallel_env(**cfg)
    policy = make_policy(f"handshake:{tmp_path / 'hs'}")
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    with torch.no_grad():
        p = torch.sigmoid(policy.model(
            torch.from_numpy(np.stack([o["own_key"] for o in obs.values()])),
            torch.from_numpy(np.stack([o["peer_keys"] for o in obs.values()])))).numpy()
    want = choose(p, meta["rule"]["threshold"], meta["rule"]["relative"])
    assert np.array_equal(np.stack(list(policy.act_all(obs).values())), want)
    with pytest.raises(CheckpointError, match="trained for N=3"):
        make_policy(f"handshake:{tmp_path / 'hs'}").reset(
            sp.parallel_env(**{**cfg, "num_drones": 2}))
    with pytest.raises(CheckpointError, match="no handshake scorer"):
        make_policy(f"handshake:{tmp_path}")


def test_handshake_rule_spans_argmax_and_threshold():
    from policies.handshake import choose

    p = np.array([[0.9, 0.6, 0.2, 0.4, 0.1], [0.45, 0.2, 0.1, 0.3, 0.4]])
    assert choose(p, 0.5, 1.0).tolist() == [[1, 0, 0, 0, 0], [0, 0, 0, 0, 0]]  # argmax
    assert choose(p, 0.3, 0.0).tolist() == [[1, 1, 0, 1, 0], [1, 0, 0, 0, 1]]  # all above
    assert choose(p, 0.3, 0.5).tolist() == [[1, 1, 0, 0, 0], [1, 0, 0, 0, 1]]  # near the best
    tied = np.array([[1.0, 1.0, 0.2]], np.float32)  # saturated sigmoids tie at exactly 1
    assert choose(tied, 0.5, 1.0).tolist() == [[1, 0, 0]]


def test_bare_names_are_the_shipped_policies_and_unknown_names_list_the_known(cfg):
    from policies.registry import POLICIES, shipped

    for kind in ("handshake", "ppo"):
        policy = make_policy(kind)
        assert str(shipped(kind)) in policy.name
        with pytest.raises(CheckpointError, match="N=6|num_drones 6 there"):  # six drones
            policy.reset(sp.parallel_env(**cfg))
    for kind in ("handshake-pose", "ppo-pose"):  # the registered swarm's
        policy = make_policy(kind)
        assert str(shipped(kind)) in policy.name and policy.name.startswith(kind[:-5] + ":")
        with pytest.raises((CheckpointError, ConfigError)):  # unregistered, three drones
            policy.reset(sp.parallel_env(**cfg))
    with pytest.raises(ConfigError, match="known: " + ", ".join(POLICIES).replace("[", r"\[")
                       .replace("]", r"\]")):
        make_policy("handshak")


def test_ppo_over_a_frozen_handshake_prior(cfg, tmp_path):
    """``prior``: the scorer's weights ride in the policy, unchanged by PPO's updates, and
    the saved policy scores peers exactly as the scorer does."""
    import torch

    from policies.handshake import HandshakeConfig, HandshakePolicy, train_handshake
    from policies.sb3 import load_policy
    from policies.train import PPOConfig, train_ppo

    small = {k: v for k, v in cfg.items() if k != "split"}
    train_env = sp.parallel_env(**{**small, "split": "train", "max_cycles": 4})
    train_handshake(train_env, HandshakeConfig(episodes=2, epochs=20, calibrate_episodes=0),
                    tmp_path / "hs", progress=False)
    pc = PPOConfig(timesteps=48, copies=2, n_steps=8, batch_size=24, n_epochs=2,
                   save_every=48, lr=1e-2, prior=str(tmp_path / "hs"),
                   env={**small, "split": "train", "max_cycles": 4})
    out = train_ppo(pc, tmp_path / "run", progress=False)
    env = sp.parallel_env(**cfg)
    policy, meta = load_policy(out, env)
    assert meta["extractor"]["prior_hidden"] == 64
    assert meta["train_config"]["prior"] == str(tmp_path / "hs")  # not the shipped one
    scorer = HandshakePolicy(tmp_path / "hs").model
    obs, _ = env.reset(seed=0)
    own = torch.from_numpy(np.stack([o["own_key"] for o in obs.values()]))
    peers = torch.from_numpy(np.stack([o["peer_keys"] for o in obs.values()]))
    with torch.no_grad():
        # lr 1e-2 for two epochs would have moved any weight that PPO could update.
        assert torch.equal(policy.features_extractor.prior(own, peers), scorer(own, peers))
    # Resumed from ppo.zip (SB3 rebuilds the extractor from its saved kwargs): still frozen.
    train_ppo(PPOConfig(**{**pc.__dict__, "timesteps": 96}), out, progress=False)
    policy, _ = load_policy(out, env)
    with torch.no_grad():
        assert torch.equal(policy.features_extractor.prior(own, peers), scorer(own, peers))
    with pytest.raises(CheckpointError, match="differs in prior"):
        train_ppo(PPOConfig(**{**pc.__dict__, "prior": None}), out, progress=False)
    with pytest.raises(CheckpointError, match="trained for N=3"):  # checked before any work
        train_ppo(PPOConfig(**{**pc.__dict__, "env": {**pc.env, "num_drones": 2}}),
                  tmp_path / "run3", progress=False)
    with pytest.raises(CheckpointError, match="no handshake scorer"):
        train_ppo(PPOConfig(**{**pc.__dict__, "prior": str(tmp_path)}), tmp_path / "run2",
                  progress=False)


def test_a_deployable_policy_sees_only_its_own_view(cfg):
    """What evaluation hands a deployable policy: an AgentView (no environment, no ground
    truth) and, per agent, its own link record; a privileged one gets the truth handle."""
    from policies.base import OWN_INFO, GroundTruth, Policy

    seen = {"views": [], "infos": []}

    class Spy(Policy):
        name = "spy"

        def reset(self, env, seed=None):
            super().reset(env, seed)
            seen["views"].append(env)

        def act_all(self, obs, infos=None):
            seen["infos"].append(infos)
            return {a: np.ones(self.n - 1, np.int64) for a in obs}

    env = sp.parallel_env(**{**cfg, "max_cycles": 3})
    run_episodes(Spy(), env, episodes=1, seed=0)
    view = seen["views"][0]
    assert type(view) is AgentView
    assert not any(hasattr(view, k) for k in ("peer_coverage", "subset_rewards", "world",
                                              "perception", "step", "_truth"))
    assert all(v is not env for v in vars(view).values())
    first, *stepped = seen["infos"]
    assert stepped
    for info in first.values():  # the reset's own records, nothing yet: not "degraded"
        assert set(info) == set(OWN_INFO) and not info["requested"].any()
        assert info["bytes_received"] == 0
    for infos in stepped:  # every later step: the last step's own records
        for info in infos.values():
            assert set(info) == set(OWN_INFO) and info["requested"].all()
    oracle = make_policy("oracle", env)
    run_episodes(oracle, env, episodes=1, seed=0)
    assert type(oracle.env) is AgentView and isinstance(oracle.truth, GroundTruth)
    assert not any(v is env for v in vars(oracle.truth).values())  # not the whole env


def test_privileged_fields_stay_out_of_what_agents_and_adapters_see(cfg):
    """The ground truth (true degraded drones, coverage, the oracle's peers) is in no
    default infos (ParallelEnv, BatchedSwarm, SB3), no observation, and reaches a policy
    only as a GroundTruth handle given to its constructor."""
    from main_env.env.batched import BatchedSwarm
    from main_env.env.infos import INFO_FIELDS, PRIVILEGED_FIELDS
    from main_env.env.swarm_env import PrivilegedInfoWarning
    from main_env.wrappers.sb3 import SwarmVecEnv
    from policies.base import GroundTruth, Oracle

    leaks = set(PRIVILEGED_FIELDS) | {"privileged"}
    env = sp.parallel_env(**{**cfg, "max_cycles": 2})
    obs, infos = env.reset(seed=0)
    for _ in range(2):
        assert all(set(i) == set(INFO_FIELDS) for i in infos.values())
        assert all(not leaks & set(o) for o in obs.values())
        truth = {a: env.privileged(a) for a in env.possible_agents}
        assert all(set(r) == set(PRIVILEGED_FIELDS) for r in truth.values())
        assert sum(r["degraded"] for r in truth.values()) == 1
        # Each call is a copy: what a caller changes, the environment's record keeps.
        first = env.possible_agents[0]
        kept, r0 = env.privileged(first), truth[first]
        r0["peer_coverage"][:] = -1.0
        r0["oracle_peers"][:] = ~r0["oracle_peers"]
        again = env.privileged(first)
        assert np.array_equal(again["peer_coverage"], kept["peer_coverage"], equal_nan=True)
        assert np.array_equal(again["oracle_peers"], kept["oracle_peers"])
        assert not np.array_equal(again["oracle_peers"], r0["oracle_peers"])
        obs, _, _, _, infos = env.step({a: np.ones(env.n - 1, int) for a in env.agents})
    venv = BatchedSwarm(2, seed=0, **{**cfg, "max_cycles": 2})
    venv.reset()
    assert not leaks & set(venv.reset_infos)
    info = venv.step(np.ones((2, env.n, env.n - 1), int))[4]
    assert not leaks & set(info) and set(venv.privileged) == set(PRIVILEGED_FIELDS)
    sb3 = SwarmVecEnv({**cfg, "max_cycles": 2}, copies=1)
    flat = sb3.reset()
    assert not leaks & set(flat) and not leaks & set(sb3.reset_infos[0])
    sb3.step_async(np.ones((env.n, env.n - 1), int))
    assert all(not leaks & set(i) for i in sb3.step_wait()[3])
    # The one switch: a warning, then the same record in the infos.
    with pytest.warns(PrivilegedInfoWarning, match="trains on the answer"):
        loud = sp.parallel_env(**{**cfg, "max_cycles": 2, "privileged_infos": True})
    _, infos = loud.reset(seed=0)
    _, _, _, _, infos = loud.step({a: np.ones(loud.n - 1, int) for a in loud.agents})
    for a, i in infos.items():
        assert i["privileged"].keys() == loud.privileged(a).keys()
        assert np.array_equal(i["privileged"]["peer_coverage"],
                              loud.privileged(a)["peer_coverage"])
    # Privileged policies are built with their environment's truth, or not at all.
    with pytest.raises(ConfigError, match="not a deployable policy"):
        make_policy("oracle")
    with pytest.raises(ConfigError, match="needs a GroundTruth"):
        Oracle(AgentView(env))
    with pytest.raises(ConfigError, match="another environment's ground truth"):
        reset_policy(Oracle(GroundTruth(env)), loud)


def test_cluster_standard_error():
    from policies.evaluate import _cluster_se, _se

    rng = np.random.default_rng(0)
    v = rng.normal(size=50)
    # One step per run: the usual standard error.
    assert _cluster_se(v, np.arange(50)) == pytest.approx(_se(v))
    # Runs whose steps move together: wider than the steps' error, and the runs' means
    # decide it (equal sizes: their standard error exactly).
    runs = np.repeat(np.arange(5), 10)
    shifted = v + np.repeat(rng.normal(scale=3, size=5), 10)
    means = shifted.reshape(5, 10).mean(1)
    assert _cluster_se(shifted, runs) == pytest.approx(means.std(ddof=1) / np.sqrt(5))
    assert _cluster_se(shifted, runs) > 2 * _se(shifted)
    assert _cluster_se(v, np.zeros(50, int)) is None


def test_results_and_figures_say_which_swarm_they_measured():
    from policies.evaluate import swarm_setting

    assert swarm_setting({}) == "alignment learned (the paper's MAIN)"
    assert swarm_setting({"alignment": "pose", "send": "needed"}) == (
        "alignment pose, pose noise 0.2 m / 0.2 deg, send needed")
    assert swarm_setting({"alignment": "pose+learned", "pose_noise": [2.0, 2.0]}) == (
        "alignment pose+learned, pose noise 2 m / 2 deg")
    # as a results file holds them (every value a string)
    assert swarm_setting({"alignment": "pose", "pose_noise": "(1.0, 2.0)",
                          "send": "needed"}) == (
        "alignment pose, pose noise 1 m / 2 deg, send needed")
    # a scenario's options beneath what was given
    assert swarm_setting({"scenario": "contention"}) == (
        "alignment pose, pose noise 0.2 m / 0.2 deg, send needed")
    assert swarm_setting({"scenario": "bad-gps", "pose_noise": "(0.5, 0.5)"}) == (
        "alignment pose+learned, pose noise 0.5 m / 0.5 deg")
    assert swarm_setting({"alignment": "None", "pose_noise": "None"}).startswith(
        "alignment learned")


@pytest.mark.parametrize("bits, warned", [(0, "asks no peer"), (1, "asks every peer"),
                                          (None, None)])
def test_training_warns_when_the_policy_learnt_a_constant(bits, warned):
    import warnings
    from types import SimpleNamespace

    from policies.train import DegenerateTrainingWarning, _warn_if_constant

    obs = {"image": np.zeros((4, 2, 8, 8, 3), np.uint8)}  # (n_steps, copies, ...)
    mixed = np.array([[0, 1, 0, 0, 1]] * 8)

    def predict(o, deterministic):
        n = len(o["image"])
        return (mixed if bits is None else np.full((n, 5), bits)), None

    space = SimpleNamespace(spaces={"image": SimpleNamespace(shape=(8, 8, 3))})
    model = SimpleNamespace(rollout_buffer=SimpleNamespace(full=True, observations=obs),
                            predict=predict, observation_space=space)
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        _warn_if_constant(model)
    said = [str(w.message) for w in got if w.category is DegenerateTrainingWarning]
    assert (said == []) if warned is None else (len(said) == 1 and warned in said[0])


def test_the_hand_written_policies_of_the_docs_run(make):
    import re
    from pathlib import Path

    from main_env.wrappers.views import need_map
    from policies.base import Policy, policy_actions, reset_policy

    page = (Path(__file__).resolve().parents[1] / "docs" / "policies.md").read_text()
    space: dict = {}
    for block in re.findall(r"```python\n(.*?)```", page, flags=re.S)[:2]:
        exec(compile("import numpy as np\n" + block, "docs/policies.md", "exec"), space)
    classes = [v for v in space.values() if isinstance(v, type) and issubclass(v, Policy)
               and v is not Policy]
    assert len(classes) == 2
    env = make(degraded_agents=[2], max_cycles=2)
    obs, infos = env.reset(seed=0)
    for cls in classes:
        policy = cls()
        reset_policy(policy, env, seed=0)
        acts = policy_actions(policy, obs, infos)
        assert set(acts) == set(env.agents)
    # the dirty drone asks the next drone; the clean ones ask nobody
    policy = space["AskTheNextDroneWhenDirty"]()
    reset_policy(policy, env, seed=0)
    acts = policy_actions(policy, obs, infos)
    for a in env.agents:
        dirty = need_map(obs[a], 4).any()
        want = np.zeros(5, np.int64)
        if dirty:
            want[env.peer_order(a).index((int(a[-1]) + 1) % 6)] = 1
        assert np.array_equal(np.asarray(acts[a]), want), a
    assert need_map(obs["drone_2"], 4).any()  # the noise rectangle is seen
