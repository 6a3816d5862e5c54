"""Latent transition f_theta: z_{k+1} = z_k + dz, dz = (GRU([ctx; u], z) - z) * sigmoid(MLP_alpha(u)).

ctx is z's cross-attention read of o~ (keys/values cached per control step). The GRU's own step
is h - z; scaling it by the u-controlled gate alpha(u) in (0, 1) makes z_{k+1} an interpolation
between z and the GRU proposal, so the update action sets how much of each unit moves (paper
appendix "State Transition Function"). Using h itself as dz would let ||z|| grow with K.
alpha's GELU is the tanh form: erf is not vectorised for small CPU tensors (8 us against 1 us
per call at the small size, paid every iteration).
"""

from __future__ import annotations

import torch
from torch import nn

from avavla.config import AVAConfig
from avavla.model.attention import KV, CachedCrossAttention


class Transition(nn.Module):
    def __init__(self, cfg: AVAConfig):
        super().__init__()
        Dz = cfg.latent_dim
        heads = cfg.reasoning_heads if Dz % cfg.reasoning_heads == 0 else 1
        self.attn = CachedCrossAttention(Dz, cfg.d_model, heads)
        self.gru = nn.GRUCell(Dz + cfg.update_dim, Dz)
        self.alpha = nn.Sequential(nn.Linear(cfg.update_dim, Dz), nn.GELU(approximate="tanh"), nn.Linear(Dz, Dz))

    def project(self, tokens: torch.Tensor) -> KV:
        return self.attn.project(tokens)

    def forward(self, z: torch.Tensor, u: torch.Tensor, kv: KV, bias: torch.Tensor) -> torch.Tensor:
        """dz (B, Dz) for latent z (B, Dz) and update action u (B, U)."""
        ctx = self.attn(z, kv, bias)  # (B, Dz); no LayerNorm: the GRU keeps z in (-1, 1)-ish range
        h = self.gru(torch.cat([ctx, u], dim=-1), z)  # (B, Dz)
        return (h - z) * torch.sigmoid(self.alpha(u))
