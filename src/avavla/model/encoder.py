"""Multimodal encoder psi: cameras, instruction, proprioception and history -> tokens o~.

Computed once per control step. Where things are must survive it (docs/architecture.md,
section 1; issue 8): vision tokens carry a learned embedding of their camera and grid position,
and the summary `pooled` that init, the action head and the critic read is a linear map of the
tokens in their order ("flatten"), not a mean that any permutation of the image leaves unchanged
("mean").
The instruction's tokens are cached per string in eval mode without autograd: an instruction does not change
within an episode, so a control step pays only for the images, the state MLP and the history
projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from avavla.config import AVAConfig
from avavla.model.backbones import build_text_backbone, build_vision_backbone


@dataclass
class EncodedObs:
    tokens: torch.Tensor  # (B, N, D) o~
    valid: torch.Tensor  # (B, N) bool, False on padded text tokens
    pooled: torch.Tensor  # (B, D) summary of o~ read by init, the action head and the critic (cfg.readout)

    @property
    def attn_bias(self) -> torch.Tensor:
        """(B, 1, 1, N) additive attention mask: 0 where valid, -inf on padding."""
        zeros = torch.zeros(self.valid.shape, dtype=self.tokens.dtype, device=self.tokens.device)
        return zeros.masked_fill(~self.valid, float("-inf"))[:, None, None, :]

    def select(self, idx: torch.Tensor) -> EncodedObs:
        return EncodedObs(
            self.tokens.index_select(0, idx), self.valid.index_select(0, idx), self.pooled.index_select(0, idx)
        )


class MultimodalEncoder(nn.Module):
    MODALITIES = ("vision", "text", "state", "history")

    def __init__(self, cfg: AVAConfig):
        super().__init__()
        self.cfg = cfg
        self.vision = build_vision_backbone(cfg)
        self.text = build_text_backbone(cfg)
        D = cfg.d_model
        self.state_mlp = nn.Sequential(nn.Linear(cfg.state_dim, D), nn.GELU(), nn.Linear(D, D))
        history_in = ("action" in cfg.history) * cfg.action_dim + ("latent" in cfg.history) * cfg.latent_dim
        self.history_proj = nn.Linear(history_in, D) if history_in else None
        n_vision = cfg.vision_tokens_side**2
        positions = n_vision if cfg.vision_pos == "learned" else 1
        self.camera_embed = nn.Parameter(torch.zeros(len(cfg.cameras), positions, D))  # (cams, side^2 or 1, D)
        self.type_embed = nn.Parameter(torch.zeros(len(self.MODALITIES), D))
        nn.init.normal_(self.camera_embed, std=0.02)
        nn.init.normal_(self.type_embed, std=0.02)
        if cfg.readout == "flatten":  # every vision token, the state and history tokens in place, the text's mean
            n_in = len(cfg.cameras) * n_vision + 1 + (self.history_proj is not None) + 1
            r = cfg.readout_token_dim or D
            # (B, n_in, D) -> (B, n_in, r) per token -> flattened in order -> (B, D)
            self.readout_token = nn.Linear(D, r) if cfg.readout_token_dim else None
            self.readout = nn.Sequential(nn.Linear(n_in * r, D), nn.LayerNorm(D))
        else:
            self.readout_token = self.readout = None
        self._text_cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def train(self, mode: bool = True):
        self._text_cache.clear()  # cached text tokens are stale once weights may change
        return super().train(mode)

    def _apply(self, fn, *args, **kwargs):
        self._text_cache.clear()  # .to(device / dtype): cached tokens would stay behind
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, *args, **kwargs):
        self._text_cache.clear()  # new weights, new tokens
        return super()._load_from_state_dict(*args, **kwargs)

    def encode_text(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.training or torch.is_grad_enabled():  # a cached row would carry (and free) an old graph
            return self.text(texts)
        missing = sorted({t for t in texts if t not in self._text_cache})
        if missing:
            tokens, valid = self.text(missing)
            self._text_cache.update({t: (tokens[i], valid[i]) for i, t in enumerate(missing)})
        rows = [self._text_cache[t] for t in texts]
        return torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows])

    def forward(
        self, images: list[torch.Tensor], state: torch.Tensor, texts: list[str], history: torch.Tensor | None
    ) -> EncodedObs:
        """images: per camera uint8 (B, H, W, 3); state (B, S) normalised; history (B, Hh) or None."""
        te = self.type_embed
        parts = [self.vision(img) + self.camera_embed[i] + te[0] for i, img in enumerate(images)]
        text, text_valid = self.encode_text(texts)
        parts.append(text.to(state.dtype) + te[1])
        parts.append((self.state_mlp(state) + te[2])[:, None])
        if self.history_proj is not None:
            parts.append((self.history_proj(history) + te[3])[:, None])
        tokens = torch.cat(parts, dim=1)  # (B, N, D)
        B, N = tokens.shape[:2]
        valid = torch.ones(B, N, dtype=torch.bool, device=tokens.device)
        start = sum(p.shape[1] for p in parts[: len(images)])
        valid[:, start : start + text.shape[1]] = text_valid
        return EncodedObs(tokens, valid, self._pool(tokens, valid, parts, len(images), text_valid))

    def _pool(
        self,
        tokens: torch.Tensor,
        valid: torch.Tensor,
        parts: list[torch.Tensor],
        n_images: int,
        text_valid: torch.Tensor,
    ) -> torch.Tensor:
        if self.readout is None:
            w = valid.unsqueeze(-1).to(tokens.dtype)
            return (tokens * w).sum(1) / w.sum(1)  # (B, D) masked mean
        text = parts[n_images]
        w = text_valid.unsqueeze(-1).to(text.dtype)
        text_mean = (text * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1.0)  # (B, 1, D)
        ordered = torch.cat([*parts[:n_images], *parts[n_images + 1 :], text_mean], dim=1)  # (B, n_in, D)
        if self.readout_token is not None:
            ordered = self.readout_token(ordered)  # (B, n_in, r)
        return self.readout(ordered.flatten(1))  # (B, D)
