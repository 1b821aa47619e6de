"""TorchRL's PettingZoo wrapper runs the environment unmodified, and BenchMARL's tasks
(policies/benchmarl.py) run MAPPO and IPPO for a few frames, registered and not."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("benchmarl")

from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from main_env import swarm_perception_v0 as sp  # noqa: E402
from main_env.errors import ConfigError  # noqa: E402

REGISTERED = {"alignment": "pose", "observe_poses": True}


@pytest.mark.parametrize("registered", [False, True], ids=["paper", "registered"])
def test_torchrl_wraps_the_environment(tiny_root, registered):
    kw = REGISTERED if registered else {}
    env = PettingZooWrapper(env=sp.parallel_env(data=str(tiny_root), max_cycles=3, **kw),
                            return_state=True, categorical_actions=True, seed=0)
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout["drone", "action"].shape == (3, 6, 5)
    obs = rollout["drone", "observation"]
    assert ("peer_poses" in obs.keys()) == registered
    assert rollout["state"].shape == (3, 6, 128, 128, 4)


def test_task_specs_and_rollout(tiny_root):
    from main_env.wrappers.benchmarl import task

    t = task("registered", {"data": str(tiny_root), "max_cycles": 3})
    env = t.get_env_fun(1, False, 0, "cpu")()
    check_env_specs(env)
    spec = t.observation_spec(env)["drone", "observation"]
    assert spec["image"].shape == (6, 32, 32, 3)  # pooled 4 x 4, channels last
    # keys (5 x 32), own key (32), budget, poses (12 + 5 x 12), feedback (5 x 6), need map
    assert spec["vector"].shape == (6, 160 + 32 + 1 + 12 + 60 + 30 + 32 * 32)
    assert t.action_spec(env)["drone", "action"].space.n == 32
    assert t.state_spec(env) is None and t.max_steps(env) == 3
    rollout = env.rollout(2)
    image = rollout["drone", "observation", "image"]
    assert image.dtype.is_floating_point and 0.0 <= float(image.min()) <= float(image.max()) <= 1.0
    assert (rollout["drone", "info", "t"][-1] == 2).all()


def test_the_view_pools_scales_and_flattens(tiny_root):
    from main_env.wrappers.benchmarl import make_view

    view = make_view({"data": str(tiny_root), "max_cycles": 2, **REGISTERED})
    raw, _ = view.env.reset(seed=2)
    flat = view._flat(raw)
    for a, o in raw.items():
        # every view's one downsampler: each 4 x 4 block's mean, rounded half up, in [0, 1]
        mean = o["image"].astype(np.float64).reshape(32, 4, 32, 4, 3).mean((1, 3))
        np.testing.assert_allclose(flat[a]["image"], np.floor(mean + 0.5) / 255, atol=1e-6)
        parts = [np.ravel(o[k]) for k in view.env.observation_space(a).spaces if k != "image"]
        np.testing.assert_array_equal(flat[a]["vector"], np.concatenate(parts))


def test_a_joint_choice_is_the_request_of_its_bits(tiny_root):
    from main_env.wrappers.benchmarl import make_view, request_bits

    assert request_bits(0b10110, 5).tolist() == [0, 1, 1, 0, 1]
    view = make_view({"data": str(tiny_root), "max_cycles": 3})
    view.reset(seed=0)
    choices = {a: i * 5 for i, a in enumerate(view.possible_agents)}
    *_, infos = view.step(choices)
    for a, c in choices.items():
        assert infos[a]["requested"].tolist() == request_bits(c, 5).tolist()


def test_single_request_mode(tiny_root):
    from main_env.wrappers.benchmarl import task

    t = task("default", {"data": str(tiny_root), "max_cycles": 2, "action_mode": "single"})
    env = t.get_env_fun(1, False, 0, "cpu")()
    assert t.action_spec(env)["drone", "action"].space.n == 6  # nobody, or one of 5 peers
    env.rollout(2)


def test_bad_tasks_are_refused(tiny_root):
    from main_env.wrappers.benchmarl import task

    data = {"data": str(tiny_root)}
    with pytest.raises(ConfigError, match="unknown BenchMARL task 'windy'.*unseen-dirt"):
        task("windy", data)
    with pytest.raises(ConfigError, match="action_mode 'pairs'.*joint, single"):
        task("default", {**data, "action_mode": "pairs"})
    with pytest.raises(ConfigError, match="image_downsample 3 does not divide the 128 x 128"):
        task("default", {**data, "image_downsample": 3}).get_env_fun(1, False, 0, "cpu")
    with pytest.raises(ConfigError, match="4 x 4 image.*at least 8 x 8"):
        task("default", {**data, "image_downsample": 32}).get_env_fun(1, False, 0, "cpu")
    with pytest.raises(ConfigError, match="discrete"):
        task("default", data).get_env_fun(1, True, 0, "cpu")


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_a_few_frames_train_and_evaluate(tiny_root, tmp_path, algo):
    from policies.base import policy_actions, reset_policy
    from policies.benchmarl import train
    from policies.registry import make_policy

    config = {"data": str(tiny_root), "max_cycles": 2, **REGISTERED}
    record = train("default", config, tmp_path / algo, algo=algo, frames=8,
                   frames_per_batch=4, envs=2, minibatch=4, epochs=1, log=None)
    assert [r["env_steps"] for r in record["iterations"]] == [4, 4]
    assert record["agent_steps"] == 48 and record["agent_steps_per_s"] > 0
    saved = json.loads((tmp_path / algo / "run.json").read_text())
    assert saved["algorithm"] == algo and saved["view"]["action_mode"] == "joint"

    policy = make_policy(f"benchmarl:{tmp_path / algo}")
    env = sp.parallel_env(data=str(tiny_root), max_cycles=2, **REGISTERED)
    obs, infos = env.reset(seed=3)
    reset_policy(policy, env)
    acts = policy_actions(policy, obs, infos)
    assert set(acts) == set(env.agents)
    assert all(a.shape == (5,) and set(np.unique(a)) <= {0, 1} for a in acts.values())
    env.step(acts)

    other = sp.parallel_env(data=str(tiny_root), max_cycles=2)  # no poses in the keys
    other.reset(seed=0)
    with pytest.raises(ConfigError, match="its observations hold .* numbers beside the image"):
        reset_policy(policy, other)


def test_the_gate_masks_a_clean_drone(tiny_root):
    from main_env.wrappers.benchmarl import make_view, task

    view = make_view({"data": str(tiny_root), "max_cycles": 2, "gate": True})
    obs, _ = view.reset(seed=0)
    masks = {a: o["action_mask"] for a, o in obs.items()}
    dirty = [a for a, m in masks.items() if m.all()]
    assert dirty and len(dirty) < len(masks)  # the degraded drone may ask, the others not
    assert all(m.tolist() == [1] + [0] * 31 for a, m in masks.items() if a not in dirty)

    t = task("default", {"data": str(tiny_root), "max_cycles": 2, "gate": True})
    env = t.get_env_fun(1, False, 0, "cpu")()
    assert t.action_mask_spec(env)["drone", "action_mask"].shape == (6, 32)
    rollout = env.rollout(2)
    clean = ~rollout["drone", "action_mask"][..., 1:].any(-1)
    assert clean.any() and (rollout["drone", "action"][clean] == 0).all()
