"""PPO's two formulas, written once for every hand-written PPO loop here (the suite
trainer, ``policies/suite.py``, and the single-file ``examples/ppo_who2ask.py``):
generalised advantage estimation and the clipped surrogate objective."""

from __future__ import annotations

import torch


def gae(rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float,
        dones: torch.Tensor | None = None, next_value: torch.Tensor | None = None
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns), float (T, B), of ``rewards`` and ``values`` (T, B).
    ``dones`` (T, B), 1 where an episode ended after step t (its next value is not
    bootstrapped); None: the sequences are whole episodes ending at T. ``next_value``
    (B,): the value after the last step (None: 0, nothing follows)."""
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    end = torch.zeros_like(values[0]) if next_value is None else next_value
    for t in reversed(range(len(rewards))):
        nxt = end if t == len(rewards) - 1 else values[t + 1]
        if dones is None:
            last = rewards[t] + gamma * nxt - values[t] + gamma * lam * last
        else:
            live = 1.0 - dones[t]
            delta = rewards[t] + gamma * nxt * live - values[t]
            last = delta + gamma * lam * live * last
        adv[t] = last
    return adv, adv + values


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip: float,
                      weight: torch.Tensor | None = None) -> torch.Tensor:
    """PPO's clipped policy loss (to minimise) of probability ratios and advantages of
    one shape: the mean over the samples, or with ``weight`` (0/1, the same shape) over
    the samples it keeps."""
    kept = torch.min(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    if weight is None:
        return -kept.mean()
    return -(kept * weight).sum() / weight.sum().clamp(min=1.0)
