"""swarm_perception_v0: PettingZoo conformance, determinism, accounting and bad input."""

from __future__ import annotations

import pickle
import types

import numpy as np
import pytest
import torch
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test

from main_env import swarm_perception_v0 as sp
from main_env.env.perception import Job, Message
from main_env.errors import ActionError, ConfigError
from main_env.models.variants import build_model


def rollout(env, seed, episodes=2, action_seed=0):
    """Every observation, reward and info of ``episodes`` episodes with seeded actions."""
    rng = np.random.default_rng(action_seed)
    log = []
    for e in range(episodes):
        obs, infos = env.reset(seed=seed if e == 0 else None)
        log.append(("reset", obs, infos))
        while env.agents:
            if env.config.single_request:
                acts = {a: int(rng.integers(0, env.n)) for a in env.agents}
            else:
                acts = {a: rng.integers(0, 2, env.n - 1) for a in env.agents}
            out = env.step(acts)
            log.append(out)
    return log


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and np.isnan(a):  # at reset nothing is measured: NaN
        return isinstance(b, float) and np.isnan(b)
    return a == b


def test_parallel_and_aec_api(make):
    parallel_api_test(make(), num_cycles=8)
    api_test(sp.env(data=make.keywords["data"], model=make.keywords["model"]), num_cycles=8)


@pytest.mark.parametrize("config", [
    dict(single_request=True),
    dict(num_drones=2, codec="int8", reward="iou", team_reward=True),
    dict(num_drones=3, codec="fp16", reward_region="frame", degraded_agents=[0, 2]),
    dict(bandwidth_budget=60_000, drop_prob=0.5, latency_steps=1, degraded_agents=0.5),
    dict(degradation="blur", degradation_drift=2.0, key_grid=2, max_cycles=3),
    # registered swarms: noisy poses, needed cells under a budget, poses observed
    dict(num_drones=3, alignment="pose", pose_noise=(1.0, 1.0), send="needed",
         observe_poses=True, bandwidth_budget=60_000, max_cycles=3),
    dict(num_drones=3, alignment="pose+learned", depth_noise=0.05, pose_noise_pool=0,
         max_cycles=3),
])
def test_parameter_grid(make, config):
    env = make(**config)
    parallel_api_test(env, num_cycles=4)
    a = rollout(make(**config), seed=3, episodes=1)
    b = rollout(make(**config), seed=3, episodes=1)
    assert same(a, b)


def test_max_cycles_and_render(make):
    mod = types.SimpleNamespace(
        parallel_env=lambda **k: make(**k),
        env=lambda **k: sp.env(data=make.keywords["data"], model=make.keywords["model"], **k))
    max_cycles_test(mod)

    def env_fn(render_mode=None):
        # "human" is not offered (metadata lists rgb_array only); render_test asks for it
        # just to read the metadata.
        return sp.env(data=make.keywords["data"], model=make.keywords["model"],
                      render_mode=None if render_mode == "human" else render_mode)

    render_test(env_fn)
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    env.step({a: np.ones(5, int) for a in env.agents})
    pic = env.render()
    assert pic.dtype == np.uint8 and pic.shape[2] == 3 and pic.shape[0] > 200


def test_the_mosaic_writes_around_the_images_and_shows_the_legend():
    from main_env.data.schema import CLASS_COLORS
    from main_env.env.mosaic import DroneView, mosaic

    cam = np.full((32, 32, 3), 7, np.uint8)  # colours nothing else in the picture uses
    dirty = np.full((32, 32, 3), 8, np.uint8)
    mask = np.zeros((32, 32), bool)
    mask[8:20, 4:30] = True
    seg = np.full((32, 32, 3), 9, np.uint8)
    names = [f"drone_{d}" for d in range(6)]
    views = [DroneView(name, dirty if d == 2 else cam, seg, mask if d == 2 else None, 0.4,
                       0.3, senders=tuple(n for n in names if n != name),
                       bytes_received=10**6) for d, name in enumerate(names)]
    pic = mosaic(views, "episode t=0   policy: allcomm", scale=2)
    # Every link on and every label written: no pixel of a clean camera is drawn over,
    # and of the degraded one only its rectangle's outline (a thin border).
    assert (pic == 7).all(-1).sum() == 5 * 64 * 64
    assert 0.85 * 64 * 64 < (pic == 8).all(-1).sum() < 64 * 64
    legend = pic[-3 * 22:]  # wrapped onto rows at this small width
    for colour in CLASS_COLORS[1:]:
        assert (legend == colour).all(-1).any()


@pytest.mark.slow
def test_same_seed_same_episodes_bit_for_bit(make):
    a = rollout(make(), seed=11, episodes=3)
    b = rollout(make(), seed=11, episodes=3)
    assert len(a) > 10 and same(a, b)
    c = rollout(make(), seed=12, episodes=3)
    assert not same(a, c)


def test_pickled_env_continues_identically(make):
    env = make()
    env.reset(seed=5)
    env.step({a: np.zeros(5, int) for a in env.agents})
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(3):
        acts = {a: np.array([1, 0, 1, 0, 1]) for a in env.agents}
        assert same(env.step(acts), clone.step(acts))


def test_spaces_and_infos(make):
    env = make()
    obs, infos = env.reset(seed=0)
    o = obs["drone_3"]
    assert env.observation_space("drone_3").contains(o)
    assert o["image"].shape == (128, 128, 3) and o["peer_keys"].shape == (5, 32)
    assert env.peer_order("drone_3") == [0, 1, 2, 4, 5]
    assert sum(env.privileged(a)["degraded"] for a in infos) == 1
    _, rew, term, trunc, info = env.step({a: np.zeros(5, int) for a in env.agents})
    for a in env.possible_agents:
        i = info[a]
        assert i["miou"] == i["miou_local"] and rew[a] == 0.0  # asked nobody: no gain
        assert i["feature_bytes_received"] == 0 and not i["granted"].any()
    deg = next(a for a in env.possible_agents if env.privileged(a)["degraded"])
    assert env.privileged(deg)["peer_coverage"].shape == (5,)
    assert env.state().shape == env.state_space.shape


def _structure(info: dict) -> dict:
    """Each field's Python type, and for arrays their dtype and shape."""
    return {k: (type(v), getattr(v, "dtype", None), np.shape(v)) for k, v in info.items()}


@pytest.mark.parametrize("config", [
    {},
    dict(bandwidth_budget=200_000, drop_prob=0.5, degraded_agents=[0, 2], max_cycles=3),
    dict(single_request=True, swarm_budget=400_000, team_reward=True, max_cycles=3),
])
def test_infos_have_one_structure(make, config):
    """The same keys, types, dtypes and shapes at reset and at every step of several
    episodes (drops and budgets included), as INFO_FIELDS names them; the same for the
    privileged record (PRIVILEGED_FIELDS)."""
    from main_env.env.infos import INFO_FIELDS, PRIVILEGED_FIELDS

    env = make(**config)
    n = env.n

    def spec(fields):
        return {name: ((np.ndarray, np.dtype(dtype), (n - 1,)) if kind == "peers" else
                       ({np.float64: float, np.int64: int, np.bool_: bool}[dtype], None, ()))
                for name, (dtype, kind, _) in fields.items()}

    want, want_truth = spec(INFO_FIELDS), spec(PRIVILEGED_FIELDS)
    seen = drops = 0
    rng = np.random.default_rng(0)
    for e in range(3):
        _, infos = env.reset(seed=5 if e == 0 else None)
        assert all(np.isnan(i["miou"]) and i["t"] == -1 and not i["requested"].any()
                   for i in infos.values())
        while True:
            assert set(infos) == set(env.possible_agents)
            for a, info in infos.items():
                assert _structure(info) == want
                assert _structure(env.privileged(a)) == want_truth
                seen += 1
                drops += int((info["granted"] & ~info["delivered"]).sum())
            if not env.agents:
                break
            acts = ({a: int(rng.integers(0, n)) for a in env.agents}
                    if env.config.single_request else
                    {a: rng.integers(0, 2, n - 1) for a in env.agents})
            infos = env.step(acts)[4]
    assert seen > 3 * n  # resets and steps of three episodes
    assert (drops > 0) == bool(config.get("drop_prob"))  # a drop: granted, not delivered


def test_the_config_table_lists_every_config_key_with_its_default():
    import dataclasses

    from main_env.env.config import EnvConfig

    fields = {f.name: f.default for f in dataclasses.fields(EnvConfig)}
    rows = {}
    for line in EnvConfig.__doc__.splitlines():
        parts = line.split(None, 2)
        if len(parts) >= 2 and parts[0] in fields:
            rest = line.strip()[len(parts[0]):].strip()
            rows[parts[0]] = rest[:12].strip()  # the default column
    assert set(rows) == set(fields)
    for key, default in fields.items():
        assert rows[key] == repr(default), (key, rows[key], default)


def test_message_sizes_count_what_is_sent():
    from main_env.env.comm import HEADER_BYTES, feature_bytes, key_bytes

    assert key_bytes(32, "fp32") == HEADER_BYTES + 128
    assert key_bytes(32, "fp16") == HEADER_BYTES + 64
    assert key_bytes(32, "int8") == HEADER_BYTES + 32 + 8  # the key's scale and offset
    assert feature_bytes(4, 2, 2, "int8") == HEADER_BYTES + 16 + 4 * 8  # per channel


def test_budget_drops_and_accounting(make):
    base = make()
    one, keys = base.message_bytes, 5 * base.key_message_bytes  # (+ peer switches)
    env = make(bandwidth_budget=1.5 * one, degraded_agents=[0])  # one message fits
    env.reset(seed=0)
    _, _, _, _, info = env.step({a: np.ones(5, int) for a in env.agents})
    for a in env.possible_agents:
        assert info[a]["requested"].all()
        # ascending peer order, until the budget is spent
        assert list(np.flatnonzero(info[a]["granted"])) == [0]
        assert info[a]["bytes_received"] == one + keys <= 1.5 * one
    # The keys an agent receives are charged first: a budget of exactly two messages
    # carries one once the keys are paid (and two swarm-wide messages only one).
    for cfg in ({"bandwidth_budget": 2 * one}, {"swarm_budget": 2 * one}):
        env = make(degraded_agents=[0], **cfg)
        env.reset(seed=0)
        _, _, _, _, info = env.step({a: np.ones(5, int) for a in env.agents})
        assert sum(info[a]["granted"].sum() for a in info) == (6 if "bandwidth_budget" in cfg
                                                              else 1), cfg
    env = make(drop_prob=1.0)
    env.reset(seed=0)
    _, rew, _, _, info = env.step({a: np.ones(5, int) for a in env.agents})
    for a in env.possible_agents:
        i = info[a]
        assert not i["delivered"].any() and i["granted"].all()
        assert i["bytes_lost"] == 5 * env.message_bytes
        assert i["miou"] == i["miou_local"]  # nothing arrived: the local output
    sent = sum(info[a]["bytes_sent"] for a in info)
    received = sum(info[a]["bytes_received"] for a in info)
    lost = sum(info[a]["bytes_lost"] for a in info)
    asks = sum(int(info[a]["granted"].sum()) for a in info) * env.request_bytes
    assert env.request_bytes == 32  # a feature request is a message header
    assert sent == received + lost + asks


@pytest.mark.parametrize("fault", ["nan", "zero"])
def test_broken_peers_give_valid_outputs_and_nan_features_are_never_selected(make, fault):
    env = make(faulty_drones=(1, 2), fault_kind=fault, degraded_agents=[0])
    env.reset(seed=0)
    only_broken = np.array([1, 1, 0, 0, 0])  # drone_0 asks drones 1 and 2 alone
    while env.agents:
        _, _, _, _, info = env.step({a: only_broken if a == "drone_0" else np.ones(5, int)
                                     for a in env.agents})
        for i in info.values():
            for k in ("miou", "miou_local", "miou_degraded_region"):
                assert 0.0 <= i[k] <= 1.0, (k, i[k])
        mine = info["drone_0"]
        assert mine["delivered"][:2].all()
        if fault == "nan":  # MAIN never selects a non-finite feature: its own output
            assert mine["miou"] == mine["miou_local"]
            assert mine["miou_degraded_region"] == mine["miou_degraded_region_local"]


def test_bad_actions_are_rejected_without_changing_state(make):
    env = make()
    env.reset(seed=1)
    ref = make()
    ref.reset(seed=1)
    good = {a: np.zeros(5, int) for a in env.agents}
    bad_cases = [
        ({**good, "drone_0": np.zeros(4, int)}, "expected shape"),
        ({**good, "drone_0": np.array([0, 2, 0, 0, 0])}, "0 or 1"),
        ({**good, "drone_0": np.array([0, np.nan, 0, 0, 0])}, "integers"),
        ({**good, "drone_0": np.array(["a"] * 5)}, "numeric"),
        ({**good, "drone_9": np.zeros(5, int)}, "unknown or finished"),
        ({k: v for k, v in good.items() if k != "drone_2"}, "no action for"),
        ([0, 1], "must be a dict"),
    ]
    for acts, msg in bad_cases:
        with pytest.raises(ActionError, match=msg):
            env.step(acts)
    assert same(env.step(good), ref.step(good))
    while env.agents:
        env.step({a: np.zeros(5, int) for a in env.agents})
    with pytest.raises(ActionError, match="reset"):
        env.step(good)


def test_config_errors(make, tiny, model):
    with pytest.raises(ConfigError, match="unknown EnvConfig key.*'colour'"):
        make(colour="red")
    with pytest.raises(ConfigError, match="num_drones must be an integer in 2..6"):
        make(num_drones=7)
    with pytest.raises(ConfigError, match="below the 5 keys every agent receives first"):
        make(bandwidth_budget=10)
    with pytest.raises(ConfigError, match="reward must be one of"):
        make(reward="accuracy")
    with pytest.raises(ConfigError, match="MAIN"):
        sp.parallel_env(data=tiny, model=build_model("inpainting"))


def test_registered_with_pettingzoo(tiny, model):
    import pettingzoo

    if not hasattr(pettingzoo, "make"):
        pytest.skip("this PettingZoo has no registry")
    env = pettingzoo.make("parallel", "main_env/SwarmPerception-v0", data=tiny, model=model)
    assert env.metadata["name"] == "swarm_perception_v0"
    assert env.metadata["is_parallelizable"] and "rgb_array" in env.metadata["render_modes"]


def test_precomputed_alignments_make_steps_warm_and_change_nothing(make, tmp_path):
    from main_env.env.precompute import precompute

    cfg = {"num_drones": 3, "degradation_pool": 2, "split": "test"}
    store = tmp_path / "store"
    counts = precompute(store, make(**cfg), splits=("test",), progress=False)
    # 1 episode x 6 steps x 6 ordered drone pairs x (3 x 3 frame pairs - 4 both degraded)
    assert counts == {"episodes_written": 1, "episodes_skipped": 0, "pairs": 180}
    assert precompute(store, make(**cfg), splits=("test",), progress=False)[
        "episodes_skipped"] == 1  # resumable: finished episodes are kept
    cold, warm = make(**cfg), make(**cfg, precomputed=str(store))
    a, b = rollout(cold, seed=3, episodes=3), rollout(warm, seed=3, episodes=3)
    assert same(a, b)
    assert cold.perception.counts["aligned"] > 0
    assert warm.perception.counts["aligned"] == 0 and warm.store.hits > 0
    clone = pickle.loads(pickle.dumps(warm))  # reopens its memory maps
    assert same(rollout(clone, seed=3, episodes=1), a[:len(rollout(cold, seed=3, episodes=1))])
    with pytest.raises(ConfigError, match=r"other codec \(stored '\w+', wanted '\w+'\)"):
        make(**cfg, codec="int8", precomputed=str(store))
    with pytest.raises(ConfigError, match="not an alignment store"):
        make(**cfg, precomputed=str(tmp_path))
    with pytest.raises(ConfigError, match="drift"):
        precompute(tmp_path / "other", make(**cfg, degradation_drift=1.0), progress=False)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="refusing"):
        precompute(tmp_path / "foreign", make(**cfg), progress=False)
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("switches,smoother", [("peer", "dense"), ("reset", "dense"),
                                               ("peer", "compact")])
def test_env_fusion_equals_the_models_forward(tiny, switches, smoother):
    # The compact layout's environment path streams the volumes (never keeping one);
    # it must fuse exactly as the training path does.
    from main_env.models.main import MainConfig

    torch.manual_seed(0)
    m = build_model("main", "lite", main_config=MainConfig(switches=switches,
                                                           smoother=smoother)).eval()
    env = sp.parallel_env(data=tiny, model=m, num_drones=3, degraded_agents=[0])
    env.reset(seed=0)
    w = env.world
    a, b, c = (w.frame_key(d, w.t) for d in range(3))
    got = env.perception.segment([Job(a, (Message(b, "fp32"), Message(c, "fp32")))],
                                 w.image)[0]
    img = [torch.from_numpy(w.image(k)).permute(2, 0, 1)[None] for k in (a, b, c)]
    with torch.no_grad():
        out = m(img[0], torch.stack([img[1][0], img[2][0]])[None])
    assert (out["source"] > 0).any()  # the check means something only if peers were used
    assert np.array_equal(got, out["logits"].argmax(1)[0].numpy())
