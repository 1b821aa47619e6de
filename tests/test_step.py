"""The step core (env/step.py): plan and settle, vectorised over copies, checked against
the rules written out by hand, and refusing malformed requests."""

from __future__ import annotations

import numpy as np
import pytest

from main_env.config import build_config
from main_env.env.comm import LinkConfig
from main_env.env.config import EnvConfig
from main_env.env.step import LinkState, Plan, Scores, StepRule, plan, settle
from main_env.errors import ActionError

N = 4
KEY = 10


def _rule(**link) -> StepRule:
    return StepRule(LinkConfig(**link), KEY, 3, build_config(EnvConfig, {}))


def _requests(rng, copies: int) -> np.ndarray:
    req = rng.random((copies, N, N)) < 0.5
    req[:, np.arange(N), np.arange(N)] = False
    return req


def test_budget_grants_in_peer_order_and_accounts_bytes():
    # each agent may receive 2 messages of 100 bytes beyond its keys
    rule = _rule(bandwidth_budget=(N - 1) * KEY + 250)
    req = np.zeros((1, N, N), bool)
    req[0, 0, [1, 2, 3]] = True
    req[0, 2, [3]] = True
    p = plan(req, 100, rule, [LinkState(np.random.default_rng(0))])
    assert p.granted[0, 0].tolist() == [False, True, True, False]  # the third is over
    assert p.granted[0, 2].tolist() == [False, False, False, True]
    assert (p.delivered == p.granted).all()  # no drops: nothing drawn
    fused = Scores(np.full((1, N), 0.5), np.full((1, N), 0.4))
    local = Scores(np.full((1, N), 0.5), np.full((1, N), 0.3))
    res = settle(p, fused, local, rule)
    keys = (N - 1) * KEY
    assert res.nbytes.received[0].tolist() == [keys + 200, keys, keys + 100, keys]
    # sent: each sender's granted messages, plus a request per granted message, plus keys
    assert res.nbytes.sent[0].tolist() == [keys + 2 * 3, keys + 100, keys + 100 + 3,
                                           keys + 100]
    assert res.nbytes.total[0] == 300 + 3 * 3 + N * keys
    assert np.allclose(res.reward, 0.1)  # iou_gain over the degraded region, no price


def test_copies_are_independent_and_forks_repeat_the_draws():
    rng = np.random.default_rng(1)
    rule = _rule(drop_prob=0.5, swarm_budget=N * (N - 1) * KEY + 300)
    req = _requests(rng, 5)
    states = [LinkState(np.random.default_rng(s)) for s in range(5)]
    forks = [s.fork() for s in states]
    together = plan(req, 100, rule, states)
    for c in range(5):
        alone = plan(req[c:c + 1], 100, rule, [forks[c]])
        assert (alone.granted[0] == together.granted[c]).all()
        assert (alone.delivered[0] == together.delivered[c]).all()
    # the swarm budget holds 3 messages per copy, and drops only lose granted ones
    assert (together.granted.sum((1, 2)) <= 3).all()
    assert not (together.delivered & ~together.granted).any()


def test_per_pair_sizes_and_team_reward():
    rng = np.random.default_rng(2)
    req = _requests(rng, 3)
    sizes = rng.integers(1, 50, (3, N, N))
    cfg = build_config(EnvConfig, {"team_reward": True, "lambda_bytes": 2.0})
    rule = StepRule(LinkConfig(), KEY, 0, cfg)
    p = plan(req, sizes, rule, [LinkState(np.random.default_rng(0)) for _ in range(3)])
    fused = Scores(rng.random((3, N)), rng.random((3, N)))
    local = Scores(rng.random((3, N)), rng.random((3, N)))
    res = settle(p, fused, local, rule)
    received = (req * sizes).sum(-1) + (N - 1) * KEY
    own = fused.region - local.region - 2.0 * received / 1e6
    assert np.allclose(res.reward, own.mean(-1, keepdims=True))
    assert np.allclose(settle(p, fused, local, rule, team=False).reward, own)


def test_observed_plan_settles_with_the_logged_bytes():
    req = np.zeros((1, N, N), bool)
    req[0, 1, 0] = True
    p = Plan.observed(req, np.zeros((1, N, N), bool))  # asked, never arrived
    assert p.granted[0, 1, 0] and not p.delivered.any()
    res = settle(p, Scores(np.zeros((1, N)), np.zeros((1, N))),
                 Scores(np.zeros((1, N)), np.zeros((1, N))), _rule())
    assert res.nbytes.received[0].tolist() == [(N - 1) * KEY] * N


@pytest.mark.parametrize("bad, match", [
    (np.zeros((1, N, N), np.int64), "bool array"),
    (np.zeros((N, N), bool), r"shape \(copies, N, N\)"),
    (np.zeros((1, N, N - 1), bool), r"shape \(copies, N, N\)"),
    (np.eye(N, dtype=bool)[None], "drone 0 of copy 0 asks itself"),
])
def test_malformed_requests_are_refused(bad, match):
    with pytest.raises(ActionError, match=match):
        plan(bad, 100, _rule(), [LinkState(np.random.default_rng(0))])


def test_one_link_state_per_copy():
    with pytest.raises(ActionError, match="one link state per copy"):
        plan(np.zeros((2, N, N), bool), 100, _rule(), [LinkState(np.random.default_rng(0))])


def _all_asked(copies: int = 1) -> np.ndarray:
    req = np.ones((copies, N, N), bool)
    req[:, np.arange(N), np.arange(N)] = False
    return req


def test_bursty_links_keep_their_state_and_move_whether_or_not_anyone_asks():
    # loss 0 when good and 1 when bad: a message is lost exactly when its link is bad
    rule = _rule(gilbert_elliott=(0.1, 0.3, 0.0, 1.0))
    state = LinkState(np.random.default_rng(3))
    lost = np.stack([~plan(_all_asked(), 100, rule, [state]).delivered[0]
                     for _ in range(4000)])
    off = ~np.eye(N, dtype=bool)
    lost = lost[:, off]  # (steps, ordered pairs)
    assert abs(lost.mean() - 0.1 / 0.4) < 0.03  # the chain's stationary share of bad
    # a loss is followed by another with the chance of staying bad, 0.7, not 0.25
    again = (lost[1:] & lost[:-1]).sum() / lost[:-1].sum()
    assert abs(again - 0.7) < 0.04
    # the chain moves on steps without requests: the same draws follow either way
    a, b = LinkState(np.random.default_rng(4)), LinkState(np.random.default_rng(4))
    plan(_all_asked(), 100, rule, [a])
    plan(np.zeros((1, N, N), bool), 100, rule, [b])
    assert (a.state == b.state).all()
    assert (plan(_all_asked(), 100, rule, [a]).delivered
            == plan(_all_asked(), 100, rule, [b]).delivered).all()


def test_bursty_and_independent_losses_are_one_model_each():
    with pytest.raises(Exception, match="two loss models"):
        LinkConfig(drop_prob=0.1, gilbert_elliott=(0.1, 0.3, 0.0, 1.0))
    with pytest.raises(Exception, match="four probabilities"):
        LinkConfig(gilbert_elliott=(0.1, 0.3, 2.0, 1.0))
    with pytest.raises(Exception, match="change state"):
        LinkConfig(gilbert_elliott=(0.0, 0.0, 0.0, 1.0))


def test_a_random_grant_order_shares_a_swarm_budget_fairly():
    # two replies a step for three askers of two peers each
    req = np.zeros((1, N, N), bool)
    req[0, :3, 3] = True
    req[0, 0, 1] = req[0, 1, 2] = req[0, 2, 0] = True
    wins = {}
    for order in ("index", "random"):
        rule = _rule(swarm_replies=2, grant_order=order)
        state = LinkState(np.random.default_rng(5))
        got = np.stack([plan(req, 100, rule, [state]).granted[0] for _ in range(3000)])
        assert (got.sum((1, 2)) == 2).all()  # the budget, always used, never exceeded
        wins[order] = got.any(2).mean(0)[:3]  # how often each asker got anything
    # the first asker served takes both replies
    assert wins["index"].tolist() == [1.0, 0.0, 0.0]  # drone 0 first every step
    assert np.allclose(wins["random"], 1 / 3, atol=0.03)
