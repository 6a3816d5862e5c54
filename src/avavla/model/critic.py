"""Critic V(z, o~) for the PPO stage: one value per latent state (docs/architecture.md, section 2).

It reads the pooled observation beside z: at k = 0 the latent is only an initialisation, and
the value of a state still depends on what the cameras see.
"""

from __future__ import annotations

import torch
from torch import nn

from avavla.config import AVAConfig


class Critic(nn.Module):
    def __init__(self, cfg: AVAConfig):
        super().__init__()
        H = cfg.critic_hidden
        self.net = nn.Sequential(
            nn.Linear(cfg.latent_dim + cfg.d_model, H), nn.Tanh(), nn.Linear(H, H), nn.Tanh(), nn.Linear(H, 1)
        )

    def forward(self, z: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, pooled], dim=-1)).squeeze(-1)  # (B,)
