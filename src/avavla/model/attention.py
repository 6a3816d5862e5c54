"""Cross-attention from a query vector (or a sequence of them) to the observation tokens, keys/values cached.

o~ is fixed during the K reasoning iterations of a control step, so each attention layer
projects its keys and values once (`project`) and every iteration only pays for the query
(docs/architecture.md, section 1, "The reasoning loop is cheap").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class KV:
    k: torch.Tensor  # (B, nh, N, hs)
    v: torch.Tensor  # (B, nh, N, hs)

    def select(self, idx: torch.Tensor) -> KV:
        return KV(self.k.index_select(0, idx), self.v.index_select(0, idx))

    def prefix(self, n: int) -> KV:
        """The first n rows, as views."""
        return KV(self.k[:n], self.v[:n])


class CachedCrossAttention(nn.Module):
    def __init__(self, query_dim: int, token_dim: int, n_heads: int, width: int | None = None):
        super().__init__()
        width = width or query_dim
        if width % n_heads:
            raise ValueError(f"attention width={width} is not divisible by n_heads={n_heads}")
        self.n_heads, self.head_size = n_heads, width // n_heads
        self.q = nn.Linear(query_dim, width)
        self.kv = nn.Linear(token_dim, 2 * width)
        self.out = nn.Linear(width, query_dim)

    def project(self, tokens: torch.Tensor) -> KV:
        B, N, _ = tokens.shape
        k, v = self.kv(tokens).view(B, N, 2, self.n_heads, self.head_size).unbind(2)  # (B, N, nh, hs)
        return KV(k.transpose(1, 2).contiguous(), v.transpose(1, 2).contiguous())

    def forward(self, x: torch.Tensor, kv: KV, bias: torch.Tensor) -> torch.Tensor:
        """x (B, query_dim), or (B, T, query_dim) for a sequence of queries (the CoT decoder), attends to
        the cached tokens; bias (B, 1, 1, N) is 0 or -inf (padding)."""
        B = x.shape[0]
        if x.ndim == 3:
            q = self.q(x).view(B, x.shape[1], self.n_heads, self.head_size).transpose(1, 2)  # (B, nh, T, hs)
            y = F.scaled_dot_product_attention(q, kv.k, kv.v, attn_mask=bias)  # (B, nh, T, hs)
            return self.out(y.transpose(1, 2).reshape(B, x.shape[1], -1))
        q = self.q(x).view(B, self.n_heads, 1, self.head_size)  # (B, nh, 1, hs)
        y = F.scaled_dot_product_attention(q, kv.k, kv.v, attn_mask=bias)  # (B, nh, 1, hs)
        return self.out(y.reshape(B, -1))
