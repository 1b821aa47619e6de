"""Learned keys and queries (models/keys.py, env/keyfit.py) and the environment's
``key_source='learned'``: trained on an outcome table, counted on the wire, tabulated
like pooled keys, and refused where they do not belong."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_env import rollout, same

from main_env import swarm_perception_v0 as sp
from main_env.cli import main
from main_env.env.keyfit import (
    KeyTrainConfig,
    _auc,
    _forward,
    cached_key_data,
    key_data,
    train_keys,
)
from main_env.env.outcomes import build_outcomes
from main_env.errors import CheckpointError, ConfigError, DatasetError
from main_env.models.keys import KeyConfig, KeyNet, load_keys, save_keys

# Two drones keep the tables cheap (each alignment runs MAIN's smoother); the scoring of
# several peers is tested on synthetic data below.
CFG = {"num_drones": 2, "degradation_pool": 1}


@pytest.fixture(scope="module")
def trained(tiny, tiny_root, tmp_path_factory):
    """A train-split outcome table of the tiny preset (shipped MAIN: gains that vary) and a
    key model fitted to it by `main-env model keys` (which reads the table's pool and N)."""
    d = tmp_path_factory.mktemp("keys")
    build_outcomes(d / "table", sp.parallel_env(data=tiny, split="train", **CFG),
                   splits=("train",), progress=False)
    assert main(["model", "keys", "--outcomes", str(d / "table"), "--data", str(tiny_root),
                 "--out", str(d / "keys"), "--epochs", "2", "--quiet"]) == 0
    env = sp.parallel_env(data=tiny, split="train", outcomes=str(d / "table"), **CFG)
    return d, key_data(env, pool=4, progress=False), load_keys(d / "keys")[1]


def test_key_data_reads_the_tables_gains(tiny, trained):
    d, data, _ = trained
    env = sp.parallel_env(data=tiny, split="train", outcomes=str(d / "table"), **CFG)
    s, c, a = 5, 1, 0
    ep = data["episodes"][data["episode"][s]]
    t = int(s - np.flatnonzero(data["episode"] == data["episode"][s])[0])
    arrays = env.outcomes.episode(ep)
    rows = arrays["rows"][t, 0, c, a]
    region = arrays["scores"][rows, 1]
    want = (region[[1]] - region[0]) * 100  # the subset {peer 0} against {}
    np.testing.assert_allclose(data["gains"][s, c, a], want, rtol=1e-6)
    assert data["features"].shape[:3] == (len(data["episode"]), 2, 2)  # clean + 1 variant
    assert data["gains"].std() > 0


def test_forward_scores_each_receiver_against_its_peers_frames():
    torch.manual_seed(0)
    net = KeyNet(KeyConfig(channels=4, key_dim=8, hidden=8, pool=1)).eval()
    n, v = 3, 2
    variant = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 1]])  # one degraded drone per config
    data = {"features": np.random.default_rng(0).normal(size=(2, n, v + 1, 4, 4, 4))
            .astype(np.float16), "variant": variant,
            "peers": np.array([[1, 2], [0, 2], [0, 1]])}
    got = _forward(net, data, np.array([0, 1]))
    f = torch.from_numpy(data["features"]).float()
    for s in range(2):
        for c in range(3):
            for a in range(n):
                q = net.queries(f[s, a, variant[c, a]][None], pooled=True)
                for k, b in enumerate(data["peers"][a]):
                    key = net.keys(f[s, b, variant[c, b]][None], pooled=True)
                    want = net.score(q, key[None])[0, 0]
                    assert torch.allclose(got[s, c, a, k], want, atol=1e-5)


def test_the_rank_loss_picks_the_best_of_nobody_and_each_peer():
    from main_env.env.keyfit import _loss

    pred = torch.tensor([[[[2.0, -1.0], [0.5, 0.5]]]])  # (B=1, C=1, N=2, P=2)
    goal = torch.tensor([[[[0.3, 0.1], [-0.2, -0.1]]]])  # receiver 0: peer 0; 1: nobody
    weight = torch.tensor([[[[1.0], [0.5]]]])
    want = [torch.logsumexp(torch.tensor([0.0, 2.0, -1.0]), 0) - 2.0,
            torch.logsumexp(torch.tensor([0.0, 0.5, 0.5]), 0) - 0.0]
    got = _loss(pred, goal, weight, "rank")
    assert torch.allclose(got, (want[0] * 1.0 + want[1] * 0.5) / 1.5)
    huber = _loss(pred, goal, weight, "huber")
    per = torch.nn.functional.huber_loss(pred, goal, reduction="none")
    assert torch.allclose(huber, (per * weight).sum() / 3.0)


def test_the_pooled_path_reads_the_pooled_key():
    net = KeyNet(KeyConfig(channels=4, key_dim=3, hidden=8, pool=1, pooled_path=True)).eval()
    f = torch.randn(2, 4, 6, 6)
    with torch.no_grad():
        net.key_out.weight.zero_()
        net.key_out.weight[:, -4:] = torch.eye(3, 4)  # read only the input's mean
        net.key_out.bias.zero_()
        assert torch.allclose(net.keys(f), f.mean((2, 3))[:, :3], atol=1e-6)


def test_auc_is_the_mann_whitney_statistic():
    rng = np.random.default_rng(1)
    pos, neg = rng.integers(0, 5, 30).astype(float), rng.integers(0, 5, 40).astype(float)
    brute = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert _auc(pos, neg) == pytest.approx(brute)


def test_the_fit_learns_a_signal_it_can_see():
    """Gains that are a function of the peer's features: the keys' best-scored peer should
    be the best peer far more often than a random pick (1 in 2)."""
    rng = np.random.default_rng(0)
    s, n = 256, 3
    feats = rng.normal(size=(s, n, 2, 4, 4, 4)).astype(np.float16)
    variant = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    peers = np.array([[1, 2], [0, 2], [0, 1]])
    value = feats[:, :, :, 0].astype(np.float32).mean((-1, -2))  # (S, N, V)
    gains = np.zeros((s, 3, n, 2), np.float32)
    for c in range(3):
        for a in range(n):
            gains[:, c, a] = 10 * value[:, peers[a], variant[c, peers[a]]]
    data = {"features": feats, "variant": variant, "peers": peers}
    net = KeyNet(KeyConfig(channels=4, key_dim=8, hidden=16, pool=1))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    net.train()
    for i in range(200):
        steps = np.arange(i % 6 * 32, i % 6 * 32 + 32)  # the first 192 timesteps
        loss = ((_forward(net, data, steps) - torch.from_numpy(gains[steps]) / 10)
                ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    pred = _forward(net, data, np.arange(192, 256)).detach().numpy()
    hit = (pred.argmax(-1) == gains[192:].argmax(-1)).mean()
    assert hit > 0.9, hit


def test_trained_keys_drive_the_environment(tiny, trained):
    d, _, rec = trained
    assert {"pick_gain", "oracle_gain", "best_gain", "when_auc"} <= set(rec["best"])
    env = sp.parallel_env(data=tiny, split="test", key_source="learned",
                          key_model=str(d / "keys"), **CFG)
    obs, _ = env.reset(seed=0)
    a = env.agents[0]
    assert env.key_dim == 16 and obs[a]["peer_keys"].shape == (1, 16)
    assert env.key_message_bytes < sp.parallel_env(data=tiny, **CFG).key_message_bytes
    # own_key is the drone's query, not its broadcast key
    other = env.agents[1]
    assert not np.allclose(obs[a]["own_key"], obs[other]["peer_keys"][0], atol=1e-3)


def test_a_pickled_learned_key_env_keeps_its_key_model(tiny, trained):
    """Pickling used to drop the key model: the copy fell back to pooled keys."""
    import pickle

    d, _, _ = trained
    env = sp.parallel_env(data=tiny, split="test", key_source="learned",
                          key_model=str(d / "keys"), **CFG)
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.perception.key_net is not None
    acts = {a: np.ones(env.n - 1, np.int64) for a in env.agents}
    mine, theirs = env.step(acts)[0], clone.step(acts)[0]
    for a in mine:
        assert theirs[a]["peer_keys"].shape == (1, 16)
        assert np.array_equal(mine[a]["peer_keys"], theirs[a]["peer_keys"])
        assert np.array_equal(mine[a]["own_key"], theirs[a]["own_key"])


def test_learned_key_tables_are_the_live_steps_and_stay_apart(tiny, tiny_root, trained,
                                                             tmp_path):
    d, _, _ = trained
    cfg = {**CFG, "split": "test", "max_cycles": 4}
    learned = {"key_source": "learned", "key_model": str(d / "keys")}
    # A learned-key table from a pooled one's scores (only keys and queries computed), by
    # the CLI; its steps are the live learned-key steps, observations included.
    build_outcomes(tmp_path / "pt", sp.parallel_env(data=tiny, **cfg), splits=("test",),
                   progress=False)
    assert main(["env", "precompute", "--outcomes", "--data", str(tiny_root), "--split",
                 "test", "--degradation-pool", "1", "--num-drones", "2", "--key-source", "learned",
                 "--key-model", str(d / "keys"), "--scores-from", str(tmp_path / "pt"),
                 "--out", str(tmp_path / "lt"), "--quiet"]) == 0
    live = rollout(sp.parallel_env(data=tiny, **cfg, **learned), seed=3, episodes=2)
    env = sp.parallel_env(data=tiny, **cfg, **learned, outcomes=str(tmp_path / "lt"))
    assert same(live, rollout(env, seed=3, episodes=2))
    assert env.perception.counts["encoded"] == 0 and env.outcomes.misses == 0
    assert np.load(tmp_path / "lt" / "episode_0003.queries.npy").shape[-1] == 16
    # spatial pooled keys from the same scores (scores do not depend on the key grid)
    grid = {**cfg, "key_grid": 2}
    build_outcomes(tmp_path / "g2", sp.parallel_env(data=tiny, **grid), splits=("test",),
                   progress=False, scores_from=tmp_path / "pt")
    env = sp.parallel_env(data=tiny, **grid, outcomes=str(tmp_path / "g2"))
    assert same(rollout(sp.parallel_env(data=tiny, **grid), seed=3, episodes=1),
                rollout(env, seed=3, episodes=1))
    assert env.outcomes.misses == 0 and env.perception.counts["encoded"] == 0
    with pytest.raises(ConfigError, match="degradation_pool"):
        build_outcomes(tmp_path / "lt3", sp.parallel_env(data=tiny, **{
                           **cfg, **learned, "degradation_pool": 2}),
                       splits=("test",), progress=False, scores_from=tmp_path / "pt")
    with pytest.raises(ConfigError, match="key_source"):  # a learned table for pooled keys
        sp.parallel_env(data=tiny, **cfg, outcomes=str(tmp_path / "lt"))
    with pytest.raises(ConfigError, match="key_source"):  # and a pooled table for learned
        sp.parallel_env(data=tiny, **cfg, **learned, outcomes=str(tmp_path / "pt"))
    with pytest.raises(ConfigError, match="key_source"):  # building into the other kind
        build_outcomes(tmp_path / "lt", sp.parallel_env(data=tiny, **cfg),
                       splits=("test",), progress=False)


def test_key_models_are_refused_for_another_main_or_when_torn(tiny, trained, model, tmp_path):
    d, _, _ = trained
    with pytest.raises(CheckpointError, match="trained for the MAIN"):
        sp.parallel_env(data=tiny, model=model, key_source="learned",
                        key_model=str(d / "keys"), **CFG)
    net, doc = load_keys(d / "keys")
    save_keys(tmp_path / "k", net, doc["main"])
    (tmp_path / "k.safetensors").write_bytes(b"x" + (tmp_path / "k.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="sha256"):
        load_keys(tmp_path / "k")
    with pytest.raises(CheckpointError, match="channels=32"):
        load_keys(d / "keys", channels=8)
    with pytest.raises(ConfigError, match="needs key_model"):  # none ships yet
        sp.parallel_env(data=tiny, key_source="learned", **CFG)
    with pytest.raises(ConfigError, match="key_grid"):
        sp.parallel_env(data=tiny, key_source="learned", key_grid=2, **CFG)
    with pytest.raises(ConfigError, match="key_source"):
        sp.parallel_env(data=tiny, key_source="hashed", **CFG)
    with pytest.raises(ConfigError, match="target 'gain'"):
        env = sp.parallel_env(data=tiny, split="train", **CFG)
        train_keys(env, KeyTrainConfig(epochs=1), tmp_path / "x", progress=False)


def test_a_policy_for_one_key_source_is_refused_on_another(tiny, trained, tmp_path):
    from policies.base import reset_policy
    from policies.handshake import HandshakeConfig, HandshakePolicy, train_handshake

    d, _, _ = trained
    learned = sp.parallel_env(data=tiny, split="train", key_source="learned",
                              key_model=str(d / "keys"), outcomes=None, **CFG)
    train_handshake(learned, HandshakeConfig(episodes=1, epochs=2, calibrate_episodes=0),
                    tmp_path / "hs", progress=False)
    reset_policy(HandshakePolicy(tmp_path / "hs"), learned)  # its own kind loads
    pooled = sp.parallel_env(data=tiny, split="train", **CFG)
    with pytest.raises(CheckpointError, match="key_source=learned"):
        reset_policy(HandshakePolicy(tmp_path / "hs"), pooled)


def test_reward_labels_are_the_best_single_peer_where_asking_pays(tiny):
    from policies.handshake import collect

    env = sp.parallel_env(data=tiny, split="train", num_drones=3, degradation_pool=1,
                          max_cycles=3, lambda_bytes=0.01)
    _, labels = collect(env, 1, seed=2, progress=False, labels_from="reward")
    obs, _ = env.reset(seed=2 * 100_000)  # collect's first reset
    want = []
    while env.agents:
        paid = env.subset_rewards(list(env.agents), [(0,), (1,)])
        for a in env.agents:
            row = np.zeros(2, np.float32)
            if paid[a].max() > 0:
                row[int(paid[a].argmax())] = 1
            want.append(row)
        env.step({a: np.zeros(2, np.int64) for a in env.agents})
    assert np.array_equal(labels, np.stack(want))
    assert 0 < labels.sum() < len(labels)  # some steps pay, some do not
    with pytest.raises(ConfigError, match="labels"):
        collect(env, 1, seed=2, progress=False, labels_from="coverage")


def test_the_fit_data_cache_returns_what_it_stored_and_refuses_another_env(tiny, trained,
                                                                            tmp_path,
                                                                            monkeypatch):
    import main_env.env.keyfit as keyfit

    d, data, _ = trained
    env = sp.parallel_env(data=tiny, split="train", outcomes=str(d / "table"), **CFG)
    cache = tmp_path / "fit.npz"
    first = cached_key_data(env, 4, cache, progress=False)
    with monkeypatch.context() as m:  # read back, not recomputed
        m.setattr(keyfit, "key_data", lambda *a, **k: pytest.fail("recomputed"))
        again = cached_key_data(env, 4, cache, progress=False)
    for k, v in data.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(again[k], v)
            np.testing.assert_array_equal(first[k], v)
    assert again["episodes"] == data["episodes"]
    before = cache.read_bytes()
    with pytest.raises(ConfigError, match=r"other pool \(stored \d+, wanted \d+\)"):
        cached_key_data(env, 2, cache, progress=False)
    clean = sp.parallel_env(data=tiny, split="train", **CFG)  # no table: no gains
    with pytest.raises(ConfigError, match=r"other gains \(stored"):
        cached_key_data(clean, 4, cache, progress=False)
    assert cache.read_bytes() == before  # a refused cache is left as it was
    cache.write_bytes(before[:-8])
    with pytest.raises(DatasetError, match="sha256"):
        cached_key_data(env, 4, cache, progress=False)
    with pytest.raises(ConfigError, match=".npz"):
        cached_key_data(env, 4, tmp_path / "fit.bin", progress=False)
    nogain = cached_key_data(clean, 4, tmp_path / "clean.npz", progress=False)
    assert cached_key_data(clean, 4, tmp_path / "clean.npz", progress=False)["gains"] is None
    np.testing.assert_array_equal(nogain["coverage"], data["coverage"])


def test_live_gains_are_the_tables_for_degraded_receivers(tiny, trained):
    d, data, _ = trained
    live = key_data(sp.parallel_env(data=tiny, split="train", **CFG), pool=4, progress=False,
                    live_gains=True)
    degraded = data["variant"] > 0  # (C, N): clean receivers are not scored live (0)
    np.testing.assert_allclose(live["gains"][:, degraded], data["gains"][:, degraded],
                               rtol=1e-6, atol=1e-9)
    assert not live["gains"][:, ~degraded].any()
    np.testing.assert_array_equal(live["features"], data["features"])


def test_a_stopped_fit_data_run_resumes_by_episode(tiny, trained, tmp_path, monkeypatch):
    import main_env.env.keyfit as keyfit

    d, data, _ = trained
    env = sp.parallel_env(data=tiny, split="train", outcomes=str(d / "table"), **CFG)
    assert len(data["episodes"]) >= 2
    cache = tmp_path / "fit.npz"
    real, calls = keyfit._episode_data, []

    def stop_after_first(env, ep, *a):
        if calls:
            raise KeyboardInterrupt  # the run is stopped in its second episode
        calls.append(ep.name)
        return real(env, ep, *a)

    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(keyfit, "_episode_data", stop_after_first)
        cached_key_data(env, 4, cache, progress=False)
    parts = tmp_path / "fit.parts"
    assert not cache.exists() and (parts / f"{data['episodes'][0]}.npz").exists()
    with pytest.raises(ConfigError, match=r"parts .* other pool \(stored"):
        cached_key_data(env, 2, cache, progress=False)  # the parts are this pool's
    redone = []

    def record(env, ep, *a):
        redone.append(ep.name)
        return real(env, ep, *a)

    with monkeypatch.context() as m:
        m.setattr(keyfit, "_episode_data", record)
        again = cached_key_data(env, 4, cache, progress=False)
    assert redone == data["episodes"][1:]  # the first episode was read back
    for k, v in data.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(again[k], v)
    assert cache.exists() and not parts.exists()
