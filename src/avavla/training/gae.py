"""Generalised advantage estimation (Schulman et al. 2016) with a discount per transition.

Stage 3 flattens each control step into K reasoning decisions u_0..u_{K-1} and one action
decision a_t (docs/architecture.md, section 2), so the discount is not one constant: it is 1 between
reasoning iterations of one control step and gamma^n from the action decision to the next
control step's first iteration, n being the env steps the chunk executed.
"""

from __future__ import annotations

import torch


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    discounts: torch.Tensor,
    lam: float | torch.Tensor,
    last_value: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns) of a decision sequence; every argument is (L, *batch), time first.

    rewards[l]    reward of decision l
    values[l]     V(s_l) of the state decision l was taken in
    dones[l]      1 when the episode ended with decision l (no bootstrap from l + 1)
    discounts[l]  discount from decision l to decision l + 1
    lam           GAE lambda, a float or one per decision (L, *batch): the weight decision l gives
                  to the advantage after it (1 inside a control step keeps lambda per control step)
    last_value    V of the state after the last decision (*batch), zeros if None
    returns = advantages + values: the value targets (TD(lambda) returns).
    """
    if not rewards.shape == values.shape == dones.shape == discounts.shape:
        raise ValueError(
            f"rewards {tuple(rewards.shape)}, values {tuple(values.shape)}, dones "
            f"{tuple(dones.shape)} and discounts {tuple(discounts.shape)} must have the same shape"
        )
    next_value = torch.zeros_like(values[0]) if last_value is None else last_value.to(values.dtype)
    carry = (1.0 - dones.to(values.dtype)) * discounts.to(values.dtype)  # (L, *batch) 0 across episode ends
    lam = torch.as_tensor(lam, dtype=values.dtype, device=values.device).expand_as(values)
    advantages = torch.zeros_like(values)
    running = torch.zeros_like(values[0])
    for t in reversed(range(values.shape[0])):
        delta = rewards[t] + carry[t] * next_value - values[t]
        running = delta + lam[t] * carry[t] * running
        advantages[t] = running
        next_value = values[t]
    return advantages, advantages + values
