"""State and action normalisation, with the statistics stored as buffers in the checkpoint.

State: (x - mean) / std. Action: min-max to [-1, 1] (the action heads, the "bins" head above all,
work in that bounded range). A policy built without stats normalises nothing and says so in
`has_stats`. The rule: normalisation stays outside the model's modules and its statistics inside the
checkpoint; they come from the dataset at training time and from the checkpoint afterwards, so a
policy never silently uses stats from the current config.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from avavla.config import AVAConfig

EPS = 1e-6


def _vector(stats: dict, key: str, field: str, dim: int) -> torch.Tensor:
    if key not in stats or field not in stats[key]:
        raise ValueError(f"normalisation stats lack {key}.{field}; expected a {dim}-vector (dataset meta/stats.json)")
    v = torch.as_tensor(np.asarray(stats[key][field], dtype=np.float32)).flatten()
    if v.numel() != dim:
        raise ValueError(f"stats {key}.{field} has {v.numel()} values; expected {dim}")
    if not torch.isfinite(v).all():
        raise ValueError(f"stats {key}.{field} contains NaN or inf: {v.tolist()}")
    return v


class Normalizer(nn.Module):
    # the buffers registered in __init__ (declared for the type checker; nn.Module's __getattr__ is untyped)
    has_stats: torch.Tensor
    state_mean: torch.Tensor
    state_std: torch.Tensor
    action_min: torch.Tensor
    action_max: torch.Tensor

    def __init__(self, cfg: AVAConfig, stats: dict | None = None):
        super().__init__()
        S, A = cfg.state_dim, cfg.action_dim
        self.register_buffer("has_stats", torch.tensor(stats is not None))
        self.register_buffer("state_mean", torch.zeros(S))
        self.register_buffer("state_std", torch.ones(S))
        self.register_buffer("action_min", -torch.ones(A))
        self.register_buffer("action_max", torch.ones(A))
        if stats is not None:
            self.state_mean.copy_(_vector(stats, "observation.state", "mean", S))
            self.state_std.copy_(_vector(stats, "observation.state", "std", S))
            self.action_min.copy_(_vector(stats, "action", "min", A))
            self.action_max.copy_(_vector(stats, "action", "max", A))

    def state(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.state_mean) / (self.state_std + EPS)

    def action(self, a: torch.Tensor) -> torch.Tensor:
        span = (self.action_max - self.action_min).clamp_min(EPS)
        return (a - self.action_min) / span * 2.0 - 1.0

    def unaction(self, a: torch.Tensor) -> torch.Tensor:
        span = (self.action_max - self.action_min).clamp_min(EPS)
        return (a.clamp(-1.0, 1.0) + 1.0) / 2.0 * span + self.action_min

    def to_stats(self) -> dict:
        """The stats as plain lists (for stats.json beside the checkpoint)."""
        return {
            "observation.state": {"mean": self.state_mean.tolist(), "std": self.state_std.tolist()},
            "action": {"min": self.action_min.tolist(), "max": self.action_max.tolist()},
        }
