"""Aligners as plug-ins (env/aligner.py): the shipped three behind one interface, and a
user's own aligner run in the ParallelEnv and BatchedSwarm and kept apart in an outcome
table's identity."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from main_env import swarm_perception_v0 as sp
from main_env.env.aligner import ALIGNERS, Learned, Pose, PoseLearned, aligner_of
from main_env.env.batched import BatchedSwarm
from main_env.env.config import EnvConfig
from main_env.errors import ConfigError
from main_env.models.registration import Alignment, Registered

SMALL = {"num_drones": 3, "split": "test", "max_cycles": 3, "degradation_pool": 1,
         "pose_noise_pool": 1, "alignment": "pose", "pose_noise": (0.2, 0.2)}


@dataclass(frozen=True)
class Blind(Pose):
    """Refuses every reply: its swarm fuses nothing, whatever arrives."""

    name = "blind"
    needed_replies = False

    def align(self, receiver, geometry, stride, fa=None, fb=None, window=None):
        got = super().align(receiver, geometry, stride, fa, fb)
        al = got.alignment
        return Registered(Alignment(al.index, 0 * al.score, 0 * al.nomatch + 1),
                          refused=True)


def test_names_resolve_to_the_shipped_aligners():
    assert set(ALIGNERS) == {"learned", "pose", "pose+learned"}
    assert isinstance(aligner_of("learned"), Learned) and not aligner_of("learned").registered
    assert aligner_of("pose") == Pose() and aligner_of("pose").needed_replies
    pl = aligner_of("pose+learned", 4, "window")
    assert pl == PoseLearned(4, "window") and pl.needs_window and pl.reads_features
    assert not PoseLearned().needs_window
    assert EnvConfig(alignment="pose+learned", window_radius=4).aligner == PoseLearned(4)
    assert EnvConfig(alignment=Blind()).registered
    assert not EnvConfig().registered


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"alignment": "warp"}, "alignment must be an Aligner .* or one of"),
    ({"alignment": 3}, "alignment must be an Aligner .* got int"),
    ({"alignment": "pose", "refine": "window"}, "has no correction to choose"),
    ({"alignment": "pose", "window_radius": 4}, "searches no window"),
    ({"alignment": "pose+learned", "window_radius": 40}, "window_radius must be"),
    ({"alignment": "pose+learned", "refine": "icp"}, "refine must be one of"),
    ({"alignment": Blind(), "send": "needed"}, "send='needed' needs alignment='pose'"),
])
def test_bad_aligners_are_refused_by_name(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        sp.parallel_env(data="/nonexistent", **kwargs)


def _run(env, steps=3):
    env.reset(seed=0)
    rewards, delivered = [], 0
    for _ in range(steps):
        if not env.agents:
            break
        _, rew, _, _, infos = env.step({a: np.ones(env.n - 1, np.int64) for a in env.agents})
        rewards.append([rew[a] for a in env.possible_agents])
        delivered += sum(int(i["delivered"].sum()) for i in infos.values())
    return np.array(rewards), delivered


def test_a_user_aligner_runs_in_both_environments(tiny_root):
    # a blind aligner fuses nothing: every reward (the gain over the local-only output,
    # bytes free) is 0, which the pose swarm, whose replies fill cells, does not keep
    cfg = {"data": str(tiny_root), **SMALL, "lambda_bytes": 0.0}
    env = sp.parallel_env(**{**cfg, "alignment": Blind()})
    blind, sent = _run(env)
    assert sent > 0 and env.perception.refinements["refused"] > 0
    assert np.allclose(blind, 0.0)
    pose, _ = _run(sp.parallel_env(**cfg))
    assert not np.allclose(pose, 0.0)
    venv = BatchedSwarm(copies=2, seed=0, **{**cfg, "alignment": Blind()})
    venv.reset()
    got = [venv.step(np.ones((2, 3, 2), np.int64)) for _ in range(3)]
    assert any(info["delivered"].any() for *_, info in got)
    assert all(np.allclose(rew, 0.0) for _, rew, *_ in got)


def test_an_outcome_table_records_a_user_aligner(tiny_root):
    from main_env.env.outcomes import table_identity

    cfg = {"data": str(tiny_root), **SMALL}
    shipped = table_identity(sp.parallel_env(**cfg))
    user = table_identity(sp.parallel_env(**{**cfg, "alignment": Blind()}))
    assert "aligner" not in shipped and shipped["alignment"] == "pose"
    assert user["alignment"] == "blind"
    assert user["aligner"]["class"].endswith("test_aligner.Blind")
