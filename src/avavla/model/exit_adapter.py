"""Per-depth exit adapters: the latent an early exit decodes, corrected for its depth.

The reasoning modules and the action head are shared by every depth, so anything that teaches the
early depths the full depth's actions (Stage 4's distillation, training/depth_distill.py) moves the
full depth too: on three RL policies 400 distillation steps cost its closed-loop success 3-11
points, and the held-out drift check that stops it kept 50, 0 and 0 steps where 100 would have
paid (issue 9, docs/results.md). An exit adapter leaves the shared weights alone: at depth d <
max_steps the action head reads

    z'_d = z_d + W2_d relu(W1_d z_d + b1_d) + b2_d

instead of z_d, one small MLP per depth; at max_steps and past it z'_d = z_d. W2 and b2 start at zero
(the identity), the gate still reads z_d, and the reasoning carries on from z_d, so the full depth's
actions, the exit decisions and every later iteration are exactly the model's without it; only the
action an early exit executes changes. The early-exit loops return the corrected latent (what the head
decodes) as ReasoningResult.z, so a config that carries its latent to the next control step
(history "latent") refuses an adapter.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from avavla.config import AVAConfig


class ExitAdapter(nn.Module):
    def __init__(self, cfg: AVAConfig, generator: torch.Generator | None = None):
        super().__init__()
        n, D, h = cfg.max_steps - 1, cfg.latent_dim, cfg.exit_adapter_hidden
        bound = 1.0 / math.sqrt(D)  # nn.Linear's default init for the input layer
        self.w1 = nn.Parameter(torch.empty(n, D, h).uniform_(-bound, bound, generator=generator))
        self.b1 = nn.Parameter(torch.empty(n, h).uniform_(-bound, bound, generator=generator))
        self.w2 = nn.Parameter(torch.zeros(n, h, D))  # zero: an untrained adapter is the identity
        self.b2 = nn.Parameter(torch.zeros(n, D))

    @property
    def depths(self) -> int:
        """The depths with an adapter (1 .. depths); deeper exits decode their latent as is."""
        return self.w1.shape[0]

    def forward(self, z: torch.Tensor, depth: int) -> torch.Tensor:
        """z'_depth (B, Dz) of the latents z (B, Dz) after `depth` iterations (1-based)."""
        if depth < 1:
            raise ValueError(f"exit depth {depth}: a latent is decoded after at least one iteration")
        if depth > self.depths:
            return z
        i = depth - 1
        h = F.relu(torch.addmm(self.b1[i].to(z.dtype), z, self.w1[i].to(z.dtype)))
        return z + torch.addmm(self.b2[i].to(z.dtype), h, self.w2[i].to(z.dtype))
