"""Aligners: how a receiver lines a delivered message's features up with its own grid.

An ``Aligner`` is a plug-in of the perception service (``env/perception.py``), as a
``LinkModel`` is of the step core. The configuration's ``alignment`` names one (or is
one), and everything that depends on how a swarm aligns reads the aligner's attributes
rather than comparing names:

- ``registered``: the drones carry pose and depth sensors; an episode draws their pose
  errors, a reply carries the sender's geometry (``env/comm.py``), observations may hold
  poses and feedback, and an outcome table records the sensors' errors;
- ``needed_replies``: a sender can warp its own depth by the request's pose and answer
  only the cells the receiver asked for (``send="needed"``);
- ``reads_features``: the alignment reads MAIN's features of both frames, so a reply
  must carry the whole map around the cells it fills.

Three ship:

- ``Learned``: MAIN's learned cross-drone matching, the paper's (unregistered). The
  perception service runs it batched over every pair of a step; ``align`` is never
  called for it.
- ``Pose``: the warp of the sender's depth by the two drones' pose estimates
  (``models/registration.py warp``), with how far MAIN's features confirm it measured on
  request.
- ``PoseLearned(window_radius, refine)``: the warp, corrected by MAIN's features
  (``refine_pose`` and/or the windowed smoother) and refused where they do not confirm it.

A user's aligner subclasses ``Pose`` (or ``Aligner``) and overrides ``align``; it is given
as ``parallel_env(alignment=MyAligner())`` (docs/extending.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from main_env.errors import ConfigError
from main_env.models.registration import REFINES, Registered, register


class Aligner:
    """How a receiver aligns a delivered message (the module docstring). A registered
    aligner overrides ``align``; ``Learned`` is MAIN's own batched matching."""

    name = "aligner"
    #: the drones carry pose and depth sensors, and replies their geometry
    registered = True
    #: a sender can answer only the requested cells (``send="needed"``)
    needed_replies = False
    #: the alignment reads MAIN's features of the receiver and of the reply
    reads_features = False
    #: the alignment uses the shipped windowed smoother (``models/window.py``)
    needs_window = False

    def align(self, receiver, geometry, stride: int, fa: np.ndarray | None = None,
              fb: np.ndarray | None = None, window=None) -> Registered:
        """The alignment of a whole-map reply into the receiver's grid: ``receiver`` its
        own ``SensorRecord``, ``geometry`` what the reply carried of the sender's
        (``received_geometry``), ``stride`` pixels per feature cell, ``fa``/``fb`` MAIN's
        features (K, Hs, Ws) of both where ``reads_features`` or a confirmation is asked
        for (else None), ``window`` the windowed smoother where ``needs_window``. Returns
        ``models.registration.Registered``."""
        raise NotImplementedError

    def describe(self) -> dict:
        """The aligner's name and parameters, as outcome tables and results record them."""
        params = asdict(self) if hasattr(self, "__dataclass_fields__") else {}
        return {"name": self.name, **params}

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.describe() == other.describe()

    def __hash__(self) -> int:
        return hash((type(self), tuple(sorted(self.describe().items()))))

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "name")
        return f"{type(self).__name__}({params})"


class Learned(Aligner):
    """MAIN's learned cross-drone matching (the paper's): no poses, no depth."""

    name = "learned"
    registered = False

    def align(self, receiver, geometry, stride, fa=None, fb=None, window=None):
        raise RuntimeError("the learned alignment is MAIN's batched matching "
                           "(PerceptionService.matches); it aligns no registered reply")


class Pose(Aligner):
    """The warp of the sender's depth by the receiver's and the sender's pose estimates;
    with ``fa`` and ``fb`` also how far MAIN's features confirm it."""

    name = "pose"
    needed_replies = True

    def align(self, receiver, geometry, stride, fa=None, fb=None, window=None):
        return register(receiver, geometry, "pose", stride, fa, fb)


@dataclass(eq=False, repr=False)
class PoseLearned(Aligner):
    """The warp redone from the receiver's pose as MAIN's features re-estimate it (within
    ``window_radius`` cells of the warp), by ``refine`` (``models/registration.py
    REFINES``), and refused where the features confirm it on too few matches."""

    window_radius: int = 8
    refine: str = "pnp"

    name = "pose+learned"
    reads_features = True

    def __post_init__(self) -> None:
        r = self.window_radius
        if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 1 <= r <= 16:
            raise ConfigError(f"window_radius must be an integer in 1..16 (cells), got {r!r}")
        if self.refine not in REFINES:
            raise ConfigError(f"refine must be one of {REFINES}, got {self.refine!r}")
        self.window_radius = int(r)

    @property
    def needs_window(self) -> bool:
        return "window" in self.refine

    def align(self, receiver, geometry, stride, fa=None, fb=None, window=None):
        return register(receiver, geometry, "pose+learned", stride, fa, fb,
                        self.window_radius, self.refine, window)


#: The aligners a configuration can name.
ALIGNERS = {"learned": Learned, "pose": Pose, "pose+learned": PoseLearned}


def aligner_of(spec, window_radius: int = 8, refine: str = "pnp") -> Aligner:
    """The aligner a config names: ``spec`` (an ``Aligner``, or a name of ``ALIGNERS``);
    ``window_radius`` and ``refine`` are ``pose+learned``'s options, refused with any
    other aligner when they are not the defaults. ConfigError for an unknown name or a
    spec that is not an aligner."""
    options = {"window_radius": window_radius, "refine": refine}
    changed = {k: v for k, v in options.items()
               if v != PoseLearned.__dataclass_fields__[k].default}
    if isinstance(spec, str):
        if spec not in ALIGNERS:
            raise ConfigError(f"alignment must be an Aligner (env/aligner.py) or one of "
                              f"{tuple(ALIGNERS)}, got {spec!r}")
        if spec == "pose+learned":
            return PoseLearned(**options)
        spec = ALIGNERS[spec]()
    elif not isinstance(spec, Aligner):
        raise ConfigError(f"alignment must be an Aligner (env/aligner.py) or one of "
                          f"{tuple(ALIGNERS)}, got {type(spec).__name__}")
    if changed:
        key, value = next(iter(changed.items()))
        if key == "refine":
            raise ConfigError(f"refine={value!r} corrects alignment='pose+learned'; "
                              f"alignment={spec.name!r} has no correction to choose")
        raise ConfigError(f"window_radius={value!r} is pose+learned's search radius; "
                          f"alignment={spec.name!r} searches no window (give the "
                          f"aligner's own options to it instead)")
    return spec
