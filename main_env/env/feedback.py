"""What a drone learns after a step, on board (``observe_feedback=True``).

Per peer, in peer order, the observation's ``feedback`` float32 (N-1, 6) holds what the
drone itself saw of its last step's request to that peer, and nothing the simulator
alone knows:

======  ==========  =================================================================
index   field       meaning
======  ==========  =================================================================
0       asked       1 if it asked the peer
1       arrived     1 if the peer's reply arrived (granted and not lost)
2       bytes       the reply's feature bytes over a whole feature map's (0 if none)
3       used        the share of its cells MAIN's selection fed from the reply
4       confirmed   the share of MAIN's windowed matches that confirm the reply's
                    alignment (registered ``send="all"``; -1 where nothing confirms:
                    no reply, or a ``send="needed"`` reply, which holds only the
                    drone's dirty cells)
5       refused     1 if ``pose+learned``'s refinement refused the reply as unconfirmed
======  ==========  =================================================================

At reset every entry is 0 but ``confirmed`` (-1). An outcome table holds fields 3-5 per
delivered subset, so the feedback is the same from a table as live.
"""

from __future__ import annotations

import numpy as np

FEEDBACK_FIELDS = ("asked", "arrived", "bytes", "used", "confirmed", "refused")
FEEDBACK_DIM = len(FEEDBACK_FIELDS)
#: ``confirmed`` where nothing confirms a reply
UNCONFIRMED = -1.0


def initial_feedback(lead: tuple[int, ...], n: int) -> np.ndarray:
    """float32 (*lead, N-1, 6): the feedback before any step."""
    out = np.zeros(lead + (n - 1, FEEDBACK_DIM), np.float32)
    out[..., 4] = UNCONFIRMED
    return out


def feedback_arrays(requests: np.ndarray, delivered: np.ndarray, sizes, message_bytes: int,
                    fusion: np.ndarray) -> np.ndarray:
    """float32 (C, N, N-1, 6): each drone's feedback on a step with ``requests`` and
    ``delivered`` bool (C, N, N), replies of ``sizes`` bytes (one, or (C, N, N) per
    pair), a whole map's ``message_bytes``, and ``fusion`` float32 (C, N, N-1, 3): per
    drone and peer the (used, confirmed, refused) of its fused job (nan confirmed where
    nothing confirms; read only where the reply arrived)."""
    c, n = requests.shape[:2]
    off = ~np.eye(n, dtype=bool)
    asked = requests[:, off].reshape(c, n, n - 1)
    arrived = delivered[:, off].reshape(c, n, n - 1)
    size = np.broadcast_to(np.asarray(sizes, np.float64), (c, n, n))[:, off]
    out = initial_feedback((c, n), n)
    out[..., 0] = asked
    out[..., 1] = arrived
    out[..., 2] = np.where(arrived, size.reshape(c, n, n - 1) / message_bytes, 0.0)
    fus = np.asarray(fusion, np.float32)
    out[..., 3] = np.where(arrived, fus[..., 0], 0.0)
    conf = np.where(np.isnan(fus[..., 1]), UNCONFIRMED, fus[..., 1])
    out[..., 4] = np.where(arrived, conf, UNCONFIRMED)
    out[..., 5] = np.where(arrived, fus[..., 2], 0.0)
    return out


def job_rows(feedback: np.ndarray | None, n: int, a: int, delivered: np.ndarray
             ) -> np.ndarray:
    """float32 (N-1, 3): a job's per-message feedback (``PerceptionService.job_feedback``:
    one row per delivered message, ascending sender) placed at drone ``a``'s peer
    positions (nan elsewhere); ``delivered`` bool (N,) its row of the step."""
    out = np.full((n - 1, 3), np.nan, np.float32)
    peers = [b for b in range(n) if b != a]
    pos = [k for k, b in enumerate(peers) if delivered[b]]
    if feedback is not None and len(pos):
        out[pos] = feedback
    return out
