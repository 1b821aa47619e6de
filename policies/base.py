"""The policy interface and the baseline policies.

Every policy emits request bits int64 (N-1,) in the environment's peer order
(``env.peer_order(agent)``); ``to_env_action`` converts them for a ``single_request``
environment (the first requested peer, 0 for nobody).

The privileged boundary is enforced by what a policy is handed, not by a flag it keeps:
``reset_policy`` gives every policy an ``AgentView`` (the swarm's size, peer order,
spaces and link sizes: what a drone knows before it flies) and ``policy_actions`` gives
a policy each agent's observation and that agent's own link record only (``OWN_INFO``:
what it asked, was granted and received, its bytes; never coverage, the oracle's peers
or whether it is degraded). Privileged policies (Oracle, BestSubset: bounds, not
deployable) are ``PrivilegedPolicy`` subclasses, which cannot be built without a
``GroundTruth`` handle of one environment (the coverage and subset rewards of its current
step): ``make_policy(name, env)`` builds it, and nothing that runs a drone has one.
Evaluation, the demo, ``env render`` and the swarm runtime all call through these two
functions.
"""

from __future__ import annotations

import itertools

import numpy as np

from main_env.env.agent_view import AgentView
from main_env.errors import ConfigError
from main_env.wrappers.views import need_map

#: The infos entries a deployable policy sees, each agent its own: its link record.
OWN_INFO = ("requested", "granted", "delivered", "bytes_received", "feature_bytes_received",
            "bytes_sent", "bytes_lost")


class GroundTruth:
    """The privileged handle of one environment (Oracle, BestSubset): its ground-truth
    coverage and subset rewards for the current step, and nothing else of it."""

    def __init__(self, env) -> None:
        self.possible_agents = list(env.possible_agents)
        self._coverage = env.peer_coverage
        self._subset_rewards = env.subset_rewards
        self._allocation_rewards = env.allocation_rewards
        self.swarm_replies = env.config.swarm_replies

    def of(self, env) -> bool:
        """Whether this handle reads ``env``'s ground truth."""
        return getattr(self._coverage, "__self__", None) is env

    def peer_coverage(self) -> np.ndarray:
        """float32 (N, N-1): share of each degraded agent's cells each peer covers."""
        return self._coverage()

    def subset_rewards(self, agents: list[str], subsets: list[tuple[int, ...]]) -> dict:
        """Per agent, the reward each request subset would give this step."""
        return self._subset_rewards(agents, subsets)

    def allocation_rewards(self, requests: np.ndarray) -> np.ndarray:
        """float64 (M, N): every agent's reward for each joint request bool (M, N, N)."""
        return self._allocation_rewards(requests)


def reset_policy(policy: Policy, env, seed: int | None = None) -> None:
    """``policy.reset`` with what a drone may know: an ``AgentView``, for every policy (a
    privileged one holds its ``GroundTruth`` from its constructor, which must be this
    environment's). ``env``: the environment, or a drone's ``AgentView`` itself (the
    per-drone runtime, where no environment exists: a privileged policy is refused)."""
    if isinstance(policy, PrivilegedPolicy) and isinstance(env, AgentView):
        raise ConfigError(f"policy {policy.name!r} reads ground truth, which a drone does "
                          f"not hold: the per-drone runtime flies deployable policies only")
    if isinstance(policy, PrivilegedPolicy) and not policy.truth.of(env):
        raise ConfigError(f"policy {policy.name!r} was built with another environment's "
                          f"ground truth; build it with make_policy(name, env) for this one")
    policy.reset(env if isinstance(env, AgentView) else AgentView(env), seed)


def policy_actions(policy: Policy, obs: dict, infos: dict | None = None) -> dict:
    """``policy.act_all`` with what it may see: each agent's observation and that
    agent's own ``OWN_INFO`` entries of the last step's infos."""
    infos = infos or {}
    infos = {a: {k: i[k] for k in OWN_INFO if k in i} for a, i in infos.items()}
    return policy.act_all(obs, infos)


class Policy:
    """Maps observations to request bits. Subclasses implement ``act`` (one agent) or
    override ``act_all`` (every live agent at once)."""

    name = "policy"

    @property
    def privileged(self) -> bool:
        """Whether it reads ground truth (a ``PrivilegedPolicy``, built with a handle)."""
        return isinstance(self, PrivilegedPolicy)

    def reset(self, env, seed: int | None = None) -> None:
        """Called after each ``env.reset`` (through ``reset_policy``): ``env`` is an
        ``AgentView``."""
        self.env = env
        self.n = env.n

    def act(self, agent: str, obs: dict, info: dict | None = None) -> np.ndarray:
        raise NotImplementedError

    def act_all(self, obs: dict, infos: dict | None = None) -> dict[str, np.ndarray]:
        infos = infos or {}
        return {a: self.act(a, o, infos.get(a)) for a, o in obs.items()}


def looks_degraded(obs: dict, stride: int = 4) -> bool:
    """Whether the drone's own camera looks dirty to it (any cell of ``need_map``)."""
    return bool(need_map(obs, stride).any())


def to_env_action(env, bits: np.ndarray):
    """Request bits -> the action format of ``env`` (an environment or an ``AgentView``)."""
    bits = np.asarray(bits, np.int64)
    if (env.single_request if isinstance(env, AgentView) else env.config.single_request):
        on = np.flatnonzero(bits)
        return int(on[0] + 1) if on.size else 0
    return bits


class NoComm(Policy):
    """Ask nobody: the local (Inpainting) output, the lower bound."""

    name = "nocomm"

    def act(self, agent, obs, info=None):
        return np.zeros(self.n - 1, np.int64)


class AllComm(Policy):
    """Ask every peer: MAIN with all the information, at the most bytes."""

    name = "allcomm"

    def act(self, agent, obs, info=None):
        return np.ones(self.n - 1, np.int64)


class RandomK(Policy):
    """Ask k peers drawn uniformly (When2com's RandCom), seeded per episode."""

    def __init__(self, k: int = 1) -> None:
        if k < 0:
            raise ConfigError(f"RandomK needs k >= 0, got {k}")
        self.k = k
        self.name = f"random{k}"

    def reset(self, env, seed=None):
        super().reset(env, seed)
        self.rng = np.random.default_rng(seed)

    def act(self, agent, obs, info=None):
        bits = np.zeros(self.n - 1, np.int64)
        bits[self.rng.choice(self.n - 1, min(self.k, self.n - 1), replace=False)] = 1
        return bits


class PrivilegedPolicy(Policy):
    """A bound, not a deployable policy: it cannot be built without ``truth``, a
    ``GroundTruth`` handle of the environment it will run on."""

    def __init__(self, truth: GroundTruth) -> None:
        if not isinstance(truth, GroundTruth):
            raise ConfigError(f"{type(self).__name__} reads ground truth: it needs a "
                              f"GroundTruth handle of its environment (make_policy(name, "
                              f"env)), got {type(truth).__name__}")
        self.truth = truth


class Oracle(PrivilegedPolicy):
    """A degraded agent asks the peer(s) whose views cover most of its degraded cells
    (ground-truth correspondences, ``truth.peer_coverage()``); clean agents ask
    nobody."""

    def __init__(self, truth: GroundTruth, k: int = 1) -> None:
        super().__init__(truth)
        self.k = k
        self.name = "oracle" if k == 1 else f"oracle{k}"

    def act_all(self, obs, infos=None):
        cov = self.truth.peer_coverage()
        out = {}
        for a in obs:
            c = cov[self.truth.possible_agents.index(a)]
            bits = np.zeros(self.n - 1, np.int64)
            if c.max() > 0:
                top = np.argsort(-c, kind="stable")[:self.k]
                bits[top[c[top] > 0]] = 1
            out[a] = bits
        return out

    def act(self, agent, obs, info=None):
        return self.act_all({agent: obs})[agent]


class BestJoint(PrivilegedPolicy):
    """Exhaustive joint search under a swarm budget of ``swarm_replies`` replies: every
    set of at most that many (asker, asked) pairs, made at once, scored by the swarm's
    summed reward this step (``truth.allocation_rewards``); the swarm makes the best.
    Under a shared budget one drone's request takes another's reply, so the per-agent
    search (``BestSubset``) is not the bound there."""

    name = "bestjoint"

    def __init__(self, truth: GroundTruth) -> None:
        super().__init__(truth)
        if truth.swarm_replies is None:
            raise ConfigError("bestjoint searches the allocations of a swarm budget of "
                              "replies (swarm_replies); without one each drone's best "
                              "subset is the joint best: use bestsubset")

    def act_all(self, obs, infos=None):
        n = self.n
        agents = self.truth.possible_agents
        pairs = [(a, b) for a in range(n) for b in range(n) if a != b]
        allocs = [c for k in range(self.truth.swarm_replies + 1)
                  for c in itertools.combinations(pairs, k)]
        req = np.zeros((len(allocs), n, n), bool)
        for s, c in enumerate(allocs):
            for a, b in c:
                req[s, a, b] = True
        best = req[int(np.argmax(self.truth.allocation_rewards(req).sum(1)))]
        out = {}
        for a in obs:
            i = agents.index(a)
            out[a] = np.delete(best[i], i).astype(np.int64)
        return out


class BestSubset(PrivilegedPolicy):
    """Exhaustive search: per agent, the subset of at most ``max_links`` peers whose
    delivered features give the highest reward this step (each agent's reward depends
    only on what it receives, so agents are searched independently). The upper bound."""

    def __init__(self, truth: GroundTruth, max_links: int | None = None) -> None:
        super().__init__(truth)
        self.max_links = max_links
        self.name = "bestsubset" if max_links is None else f"bestsubset{max_links}"

    def act_all(self, obs, infos=None):
        m = self.n - 1
        kmax = m if self.max_links is None else self.max_links
        subsets = [s for k in range(kmax + 1) for s in itertools.combinations(range(m), k)]
        rewards = self.truth.subset_rewards(list(obs), subsets)
        out = {}
        for a in obs:
            best = subsets[int(np.argmax(rewards[a]))]  # ties: the smallest subset first
            bits = np.zeros(m, np.int64)
            bits[list(best)] = 1
            out[a] = bits
        return out
