"""Link models: what a granted message meets on its way from one drone to another.

A ``LinkModel`` is a plug-in of the step core (``env/step.py``). Each step, after the
budgets have granted the requests, ``plan`` hands every copy's granted messages to the
model, which says which of them arrive. The model keeps what it must remember between
steps in a state of its own (``begin`` makes it at an episode's first step, ``deliver``
reads it and returns the next one; ``step.LinkState`` carries it with the link's random
stream and forks both for a hindsight search), and it draws only from that stream, after
the grant order's draw, so every request meets the same link.

Four ship:

- ``Lossless``: everything granted arrives (nothing is drawn);
- ``IndependentLoss(p)``: each granted message is lost with probability ``p``
  (``drop_prob``);
- ``GilbertElliott(...)``: bursty losses, a two-state Markov chain per ordered pair
  (``gilbert_elliott``);
- ``DistanceLoss(...)``: log-distance path loss with log-normal shadowing, from the two
  drones' true positions at the step (``link_model="distance"``).

A user's model subclasses ``LinkModel`` and is given as ``parallel_env(link_model=
MyLink(...))`` (docs/extending.md). ``simulated`` says whether the swarm runtime, whose
link is real, cannot fly it: a real link loses what it loses, so every loss model is
simulated.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from main_env.errors import ConfigError


class LinkModel:
    """What a granted message meets (the module docstring). Subclasses set ``name`` and
    override ``deliver`` (and ``begin`` where they keep a state); ``needs_positions``
    asks the core for the drones' true positions at each step."""

    name = "link"
    #: whether the swarm runtime's real link cannot apply it
    simulated = True
    #: whether it can lose a granted message (False: ``plan`` never calls it)
    lossy = True
    #: whether ``deliver`` reads the drones' positions
    needs_positions = False

    def begin(self, n: int) -> Any:
        """The model's state at an episode's first step, for N drones (None: none)."""
        return None

    def deliver(self, granted: np.ndarray, rng: np.random.Generator, state: Any,
                positions: np.ndarray | None) -> tuple[np.ndarray, Any]:
        """(delivered bool (N, N), the next state): which of the ``granted`` bool (N, N)
        messages (row: receiver, column: sender) arrive this step, drawn from ``rng``;
        ``positions`` float64 (N, 3), the drones' true positions in metres (None unless
        ``needs_positions``)."""
        raise NotImplementedError

    def describe(self) -> dict:
        """The model's name and parameters, as results files record them."""
        params = asdict(self) if hasattr(self, "__dataclass_fields__") else {}
        return {"name": self.name, **params}


class Lossless(LinkModel):
    """Every granted message arrives; nothing is drawn."""

    name = "lossless"
    simulated = False
    lossy = False

    def deliver(self, granted, rng, state, positions):
        return granted, state


@dataclass(frozen=True)
class IndependentLoss(LinkModel):
    """Each granted message is lost with probability ``p``, independently (one uniform
    per ordered pair and step)."""

    p: float
    name = "independent"

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ConfigError(f"drop_prob must be in [0, 1], got {self.p}")

    def deliver(self, granted, rng, state, positions):
        return granted & (rng.random(granted.shape) >= self.p), state


@dataclass(frozen=True)
class GilbertElliott(LinkModel):
    """Bursty losses: each ordered pair is a two-state (good, bad) Markov chain that
    starts in its stationary law at the episode's first step and moves every step
    whether or not anyone asks (one uniform per pair, none at the first step), then loses
    a message with its state's probability (one uniform per pair). Its state is which
    pairs are bad, bool (N, N)."""

    to_bad: float
    to_good: float
    loss_good: float
    loss_bad: float
    name = "gilbert-elliott"

    def deliver(self, granted, rng, state, positions):
        shape = granted.shape
        if state is None:
            bad = rng.random(shape) < self.to_bad / (self.to_bad + self.to_good)
        else:
            u = rng.random(shape)
            bad = np.where(state, u >= self.to_good, u < self.to_bad)
        lost = rng.random(shape) < np.where(bad, self.loss_bad, self.loss_good)
        return granted & ~lost, bad


@dataclass(frozen=True)
class DistanceLoss(LinkModel):
    """A radio whose messages are lost with a probability that grows with distance:
    log-distance path loss with log-normal shadowing.

    The received power at distance d is ``tx_power_dbm - (ref_loss_db + 10 *
    exponent * log10(d / 1 m)) + X`` with X ~ N(0, ``shadowing_db``^2), drawn per message;
    a message is lost when it falls below ``sensitivity_dbm``. So ``p_loss(d) =
    Phi((sensitivity - mean received power) / shadowing)``, one uniform per ordered pair
    and step, at the drones' true distance when the message crosses.

    The defaults are an 802.11g radio at 2.4 GHz sending at 6 Mb/s: 20 dBm (100 mW, the
    band's EIRP limit in Europe), -82 dBm sensitivity (the standard's figure for 6 Mb/s
    OFDM), the free-space loss at 1 m (40.05 dB) with exponent 2.0 (air to air, in line
    of sight above every roof) and 4 dB of shadowing. At those, half the messages are
    lost at ``range_m(0.5)``, about 1.26 km."""

    tx_power_dbm: float = 20.0
    sensitivity_dbm: float = -82.0
    ref_loss_db: float = 40.05
    exponent: float = 2.0
    shadowing_db: float = 4.0
    name = "distance"
    needs_positions = True

    def __post_init__(self) -> None:
        if self.exponent <= 0 or self.shadowing_db <= 0:
            raise ConfigError(f"DistanceLoss needs a positive path-loss exponent and "
                              f"shadowing, got exponent={self.exponent}, shadowing_db="
                              f"{self.shadowing_db}")

    def loss(self, distance_m: np.ndarray) -> np.ndarray:
        """float64 (...): the probability a message is lost over ``distance_m`` metres
        (distances under 1 m count as 1 m, the reference distance)."""
        d = np.maximum(np.asarray(distance_m, np.float64), 1.0)
        received = self.tx_power_dbm - (self.ref_loss_db + 10 * self.exponent * np.log10(d))
        z = (self.sensitivity_dbm - received) / self.shadowing_db
        return 0.5 * _erfc(-z / math.sqrt(2.0))  # (erfc keeps the small tail exact)

    def range_m(self, p_loss: float) -> float:
        """The distance in metres at which a message is lost with probability
        ``p_loss`` (in (0, 1))."""
        if not 0.0 < p_loss < 1.0:
            raise ConfigError(f"range_m needs a loss probability in (0, 1), got {p_loss}")
        z = NormalDist().inv_cdf(p_loss)
        margin = self.tx_power_dbm - self.ref_loss_db - self.sensitivity_dbm + z * self.shadowing_db
        return 10 ** (margin / (10 * self.exponent))

    def deliver(self, granted, rng, state, positions):
        if positions is None:
            raise ConfigError("DistanceLoss needs the drones' positions at each step")
        d = np.linalg.norm(positions[:, None] - positions[None, :], axis=-1)
        return granted & (rng.random(granted.shape) >= self.loss(d)), state


_erfc = np.vectorize(math.erfc, otypes=[np.float64])


#: Link models by name (``link_model="distance"``: its defaults).
LINK_MODELS = {"distance": DistanceLoss}


def link_model_of(spec, drop_prob: float = 0.0,
                  gilbert_elliott: tuple | None = None) -> LinkModel:
    """The link model a config names: ``spec`` (a ``LinkModel``, or a name of
    ``LINK_MODELS``), else ``gilbert_elliott``'s, else ``drop_prob``'s, else
    ``Lossless``. ConfigError for an unknown name, a spec that is not a model, or a
    model given beside ``drop_prob`` or ``gilbert_elliott`` (two loss models)."""
    if spec is not None:
        if isinstance(spec, str):
            if spec not in LINK_MODELS:
                raise ConfigError(f"unknown link_model {spec!r}; expected a LinkModel or one "
                                  f"of {sorted(LINK_MODELS)}")
            spec = LINK_MODELS[spec]()
        if not isinstance(spec, LinkModel):
            raise ConfigError(f"link_model must be a LinkModel (env/linkmodel.py) or one of "
                              f"{sorted(LINK_MODELS)}, got {type(spec).__name__}")
        if drop_prob > 0 or gilbert_elliott is not None:
            raise ConfigError(f"link_model {spec.name!r} and drop_prob / gilbert_elliott "
                              f"are two loss models; give one of them")
        return spec
    if gilbert_elliott is not None:
        return GilbertElliott(*(float(v) for v in gilbert_elliott))
    if drop_prob > 0:
        return IndependentLoss(float(drop_prob))
    return Lossless()
