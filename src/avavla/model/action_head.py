"""Action head pi_psi(a | z, o~): a 4-layer ReLU MLP on [z; pooled o~] producing an action chunk.

Three forms share the MLP trunk, all in normalised action space ([-1, 1] per dimension):
- "l1": regression of the chunk with an L1 loss (OpenVLA-OFT's continuous head);
- "gaussian": the same mean plus a learned state-independent log-std, for PPO sampling. Its BC
  loss is L1 on the mean, so a BC-trained "gaussian" head is the "l1" head plus a log-std;
- "bins": per-dimension softmax over n_bins (the paper's main-text Softmax form); the
  prediction is the softmax-weighted bin centre, sampling draws a bin.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from avavla.config import AVAConfig
from avavla.model.reasoning_policy import gaussian_entropy, gaussian_log_prob


@dataclass
class ActionOutput:
    mean: torch.Tensor  # (B, H, A) the deterministic prediction
    log_std: torch.Tensor | None = None  # (A,) gaussian head
    logits: torch.Tensor | None = None  # (B, H, A, n_bins) bins head

    def float(self) -> ActionOutput:
        """A float32 copy (log-probabilities under bf16 autocast)."""
        cast = lambda t: None if t is None else t.float()  # noqa: E731
        return ActionOutput(cast(self.mean), cast(self.log_std), cast(self.logits))


class ActionHead(nn.Module):
    def __init__(self, cfg: AVAConfig):
        super().__init__()
        self.kind, self.H, self.A = cfg.action_head, cfg.chunk_size, cfg.action_dim
        self.n_out = self.H * self.A * (cfg.n_bins if self.kind == "bins" else 1)
        dims = [cfg.latent_dim + cfg.d_model] + [cfg.head_hidden] * (cfg.head_layers - 1)
        layers = []
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(d_in, d_out), nn.ReLU()]
        self.trunk = nn.Sequential(*layers, nn.Linear(dims[-1], self.n_out))
        if self.kind == "gaussian":
            self.log_std = nn.Parameter(torch.full((self.A,), -1.0))
        if self.kind == "bins":
            self.register_buffer("centers", torch.linspace(-1.0, 1.0, cfg.n_bins), persistent=False)

    def forward(self, z: torch.Tensor, pooled: torch.Tensor) -> ActionOutput:
        out = self.trunk(torch.cat([z, pooled], dim=-1))
        B = z.shape[0]
        if self.kind == "bins":
            logits = out.view(B, self.H, self.A, -1)
            return ActionOutput(mean=logits.softmax(-1) @ self.centers, logits=logits)
        mean = out.view(B, self.H, self.A)
        return ActionOutput(mean=mean, log_std=self.log_std if self.kind == "gaussian" else None)

    def loss(self, out: ActionOutput, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
        """Per-sample loss (B,), averaged over the chunk's non-padded steps."""
        keep = (~is_pad).to(out.mean.dtype)  # (B, H)
        if self.kind == "bins":
            n_bins = out.logits.shape[-1]
            bins = ((target.clamp(-1, 1) + 1) / 2 * (n_bins - 1)).round().long()  # (B, H, A)
            per = F.cross_entropy(out.logits.flatten(0, 2), bins.flatten(), reduction="none").view_as(target)
        else:
            per = (out.mean - target).abs()
        per_step = per.mean(-1)  # (B, H)
        return (per_step * keep).sum(-1) / keep.sum(-1).clamp_min(1.0)

    def _require_stochastic(self) -> None:
        if self.kind == "l1":
            raise ValueError("action_head='l1' is deterministic; sampling and log-probs need 'gaussian' or 'bins'")

    def sample(self, out: ActionOutput, generator: torch.Generator | None = None) -> torch.Tensor:
        self._require_stochastic()
        if self.kind == "bins":
            probs = out.logits.softmax(-1).flatten(0, 2)
            idx = torch.multinomial(probs, 1, generator=generator).view(out.mean.shape)
            return self.centers[idx]
        noise = torch.randn(out.mean.shape, generator=generator, device=out.mean.device, dtype=out.mean.dtype)
        return out.mean + out.log_std.exp() * noise

    def log_prob(self, out: ActionOutput, action: torch.Tensor) -> torch.Tensor:
        """log pi(a) summed over the chunk: (B, H, A) -> (B,)."""
        return self.step_log_prob(out, action).sum(-1)

    def step_log_prob(self, out: ActionOutput, action: torch.Tensor) -> torch.Tensor:
        """log pi of each action of the chunk, summed over action dims: (B, H', A) -> (B, H'); action may be
        the chunk's first H' <= H steps (PPO scores only the actions the env executed)."""
        self._require_stochastic()
        n = action.shape[1]
        if self.kind == "bins":
            logits = out.logits[:, :n]
            n_bins = logits.shape[-1]
            bins = ((action.clamp(-1, 1) + 1) / 2 * (n_bins - 1)).round().long()
            return logits.log_softmax(-1).gather(-1, bins[..., None]).squeeze(-1).sum(-1)
        mean = out.mean[:, :n]
        return gaussian_log_prob(action, mean, out.log_std.expand_as(mean))

    def entropy(self, out: ActionOutput) -> torch.Tensor:
        self._require_stochastic()
        if self.kind == "bins":
            logp = out.logits.log_softmax(-1)
            return -(logp.exp() * logp).sum(-1).flatten(1).sum(-1)
        return gaussian_entropy(out.log_std.expand_as(out.mean).flatten(1))
