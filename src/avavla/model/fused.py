"""The inference-time reasoning iteration as a few fused tensor ops (no autograd, no nn.Module calls).

At the `small` size one iteration is ~40 tiny kernels, so on a CPU it costs what the framework
around them costs: an nn.Linear call takes ~8 us against ~3.5 us for the bare `addmm` it wraps.
This module runs exactly the math of `AVAModel.step(u_mode="mean")` followed by `ExitGate`, with
the same parameters, as bare ops on weights prepared once:

- every linear map of z_{k+1} shares one matmul: the gate's first layer, pi_phi's input layer,
  the transition's attention query and the GRU's hidden-side gates (the next iteration reads the
  gate's z);
- chains of linear maps are multiplied out: pi_phi's mean layer into the GRU's u-side input and
  alpha's first layer (at inference u is only an intermediate), the transition attention's output
  projection into the GRU's context-side input;
- the GRU cell and z + (h - z) * alpha are `addcmul` / `lerp`;
- the action head's first layer is split into its z part and its pooled-o~ part; the latter is
  computed once per control step.

`FusedContext` holds the per-row tensors of the samples still reasoning and does the dynamic
loop's compaction (model/early_exit.py). The prepared
weights are rebuilt when a parameter's version counter or storage changes: optimiser steps (the
default foreach kernels), `copy_`, `load_state_dict` and `.to()` are all seen. Edits through
`param.data` and `fused=True` optimisers do not bump the counter: call
`AVAModel.invalidate_inference_cache()` after those. Training never uses this path: it has no
autograd.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from avavla.model.attention import KV


class _Block(NamedTuple):
    """One pi_phi block's parameters, weights transposed for addmm."""

    n1_w: torch.Tensor
    n1_b: torch.Tensor
    n1_eps: float
    q_w: torch.Tensor
    q_b: torch.Tensor
    out_w: torch.Tensor
    out_b: torch.Tensor
    n2_w: torch.Tensor
    n2_b: torch.Tensor
    n2_eps: float
    mlp0_w: torch.Tensor
    mlp0_b: torch.Tensor
    mlp2_w: torch.Tensor
    mlp2_b: torch.Tensor
    heads: int
    head_size: int


def _t(w: torch.Tensor) -> torch.Tensor:
    """A weight (out, in) as the contiguous (in, out) right operand of addmm."""
    return w.t().contiguous()


@dataclass
class FusedContext:
    """The per-control-step tensors one iteration reads, for the samples still reasoning."""

    kv: torch.Tensor | None  # (B, N, S) the caller's key/value buffer (all rows), or None
    policy_kv: list[KV]  # views of its live prefix, per pi_phi block
    transition_kv: KV | None
    rows: torch.Tensor  # (B_live, N + head_hidden): the attention mask, then the action head's pooled-o~ term
    n_tokens: int
    undo: list | None = None  # (dst rows, their keys/values before compaction overwrote them), shared along a loop;
    # None: the caller donated the buffer (no undo copies, left reordered)

    @property
    def bias(self) -> torch.Tensor:
        """(B, 1, 1, N) additive attention mask."""
        return self.rows[:, None, None, : self.n_tokens]

    @property
    def head_pre(self) -> torch.Tensor:
        """(B, head_hidden) first action-head layer applied to pooled o~, plus its bias."""
        return self.rows[:, self.n_tokens :]

    def split(self, perm: torch.Tensor, n_keep: int) -> tuple[torch.Tensor, FusedContext]:
        """The per-row terms reordered by perm: (live rows perm[:n_keep], the exited rows' decode context)."""
        rows = self.rows.index_select(0, perm)
        return rows[:n_keep], FusedContext(None, [], None, rows[n_keep:], self.n_tokens)

    def compact(
        self, live_rows: torch.Tensor, keep: torch.Tensor, dst_t: torch.Tensor, dst: list[int], src: list[int]
    ) -> FusedContext:
        """The context of the live rows keep (new row i is old row keep[i]).

        keep is the identity except at dst, the slots of exited rows before its length, which take
        the live rows src from past it: the live rows stay a prefix of the key/value buffer and
        only the src rows are copied. What they overwrite is kept in an undo log (unless the
        caller donated the buffer); `restore` puts the caller's buffer back when the loop ends.
        """
        n = keep.shape[0]
        if self.kv is None:  # keys/values projected by the modules: select each
            return FusedContext(
                None,
                [kv.select(keep) for kv in self.policy_kv],
                self.transition_kv.select(keep),
                live_rows,
                self.n_tokens,
            )
        if dst:
            if self.undo is not None:
                self.undo.append((dst_t, self.kv.index_select(0, dst_t)))
            for d, s in zip(dst, src, strict=True):  # a row copy each: cheaper than index_copy_ for a few rows
                self.kv[d].copy_(self.kv[s])
        return FusedContext(
            self.kv,
            [kv.prefix(n) for kv in self.policy_kv],
            self.transition_kv.prefix(n),
            live_rows,
            self.n_tokens,
            self.undo,
        )

    def restore(self) -> None:
        """Put the caller's key/value rows back (the undo log, newest first)."""
        if self.kv is not None and self.undo:
            for dst_t, saved in reversed(self.undo):
                self.kv.index_copy_(0, dst_t, saved)
            self.undo.clear()


class FusedReasoner:
    """Prepared weights of one AVAModel and its iteration / decode as bare ops."""

    def __init__(self, model: nn.Module):
        self.model = model
        self.invalidate()

    def invalidate(self) -> None:
        """Forget the prepared weights (AVAModel calls this on .to(), load_state_dict and train())."""
        self._params: list[nn.Parameter] | None = None
        self._key: tuple | None = None

    def refresh(self) -> FusedReasoner:
        """Re-derive the fused weights if any parameter they read changed since they were built.

        In-place updates (optimiser steps, copy_) bump a parameter's version counter; a new
        storage (.to(), .data = ...) changes its data pointer. Checking both costs ~7 us a call.
        """
        if self._params is None:
            m = self.model
            self._params = [
                p
                for part in (m.init, m.reasoning_policy, m.transition, m.exit_gate, m.action_head)
                for p in part.parameters()
            ]
        try:
            key = tuple((p._version, p.data_ptr()) for p in self._params)
        except RuntimeError:  # parameters created under inference_mode have no version counter
            key = tuple(p.data_ptr() for p in self._params)
        if key != self._key:
            # in the parameters' dtype whatever autocast is active: weights multiplied out under a bf16 autocast
            # would be bf16, and a later call outside it would mix Float and BFloat16 (autocast casts per call)
            with torch.no_grad(), torch.autocast(self._params[0].device.type, enabled=False):
                self._build()
            self._key = key
        return self

    def _build(self) -> None:
        m = self.model
        rp, tr, gate, head = m.reasoning_policy, m.transition, m.exit_gate, m.action_head
        Dz = tr.gru.hidden_size
        self.Dz = Dz
        # one matmul for every linear map of z: [gate layer 1 | pi_phi input | attention query | GRU W_hh]
        zs = [gate.mlp[0], rp.inp, tr.attn.q]
        self.z_w = _t(torch.cat([*(lin.weight for lin in zs), tr.gru.weight_hh]))
        self.z_b = torch.cat([*(lin.bias for lin in zs), tr.gru.bias_hh])
        self.z_split = [lin.out_features for lin in zs] + [3 * Dz]
        self.blocks = [
            _Block(
                b.norm1.weight,
                b.norm1.bias,
                b.norm1.eps,
                _t(b.attn.q.weight),
                b.attn.q.bias,
                _t(b.attn.out.weight),
                b.attn.out.bias,
                b.norm2.weight,
                b.norm2.bias,
                b.norm2.eps,
                _t(b.mlp[0].weight),
                b.mlp[0].bias,
                _t(b.mlp[2].weight),
                b.mlp[2].bias,
                b.attn.n_heads,
                b.attn.head_size,
            )
            for b in rp.blocks
        ]
        self.norm = (rp.norm.weight, rp.norm.bias, rp.norm.eps)
        # every attention layer's key/value projection of o~ as one matmul
        attns = [b.attn for b in rp.blocks] + [tr.attn]
        self.kv_w = _t(torch.cat([a.kv.weight for a in attns]))
        self.kv_b = torch.cat([a.kv.bias for a in attns])
        self.kv_parts = [(a.n_heads, a.head_size) for a in attns]
        # u = W_mean x + b_mean feeds the GRU's u-side input and alpha's first layer: multiply out
        w_ih_ctx, w_ih_u = tr.gru.weight_ih[:, :Dz], tr.gru.weight_ih[:, Dz:]
        a0, a1 = tr.alpha[0], tr.alpha[2]
        w_u = torch.cat([w_ih_u, a0.weight])  # (4 Dz, U)
        # the attention output projection feeds only the GRU's context-side input: multiply out too
        self.ctx_w = _t(w_ih_ctx @ tr.attn.out.weight)  # (width, 3 Dz)
        ctx_b = w_ih_ctx @ tr.attn.out.bias
        self.x_w = _t(w_u @ rp.mean.weight)  # (W, 4 Dz)
        self.x_b = w_u @ rp.mean.bias + torch.cat([tr.gru.bias_ih + ctx_b, a0.bias])
        self.alpha_gelu = tr.alpha[1].approximate
        self.a1 = (_t(a1.weight), a1.bias)
        self.t_heads = (tr.attn.n_heads, tr.attn.head_size)
        self.gate2 = (_t(gate.mlp[2].weight), gate.mlp[2].bias)
        self.gate_out = (_t(gate.out.weight), gate.out.bias)
        # action head: the first layer's pooled-o~ columns are applied once per control step
        lins = [m for m in head.trunk if isinstance(m, nn.Linear)]
        first = lins[0]
        self.head_z = _t(first.weight[:, :Dz])
        self.head_p = (_t(first.weight[:, Dz:]), first.bias)
        self.head_rest = [(_t(lin.weight), lin.bias) for lin in lins[1:]]
        self.head_kind, self.head_shape = head.kind, (head.H, head.A)
        self.centers = getattr(head, "centers", None)
        i0, i1 = m.init[0], m.init[2]
        self.init = (_t(i0.weight), i0.bias, m.init[1].approximate, _t(i1.weight), i1.bias)

    # ------------------------------------------------------------------ the loop's pieces
    def project(self, tokens: torch.Tensor) -> tuple[torch.Tensor, list[KV]]:
        """Keys and values of every attention layer: one (B, N, S) buffer and a KV view per layer."""
        B, N, D = tokens.shape
        kv = torch.addmm(self.kv_b, tokens.reshape(B * N, D), self.kv_w).view(B, N, -1)
        return kv, self.views(kv)

    def views(self, kv: torch.Tensor) -> list[KV]:
        """(B, N, S) buffer -> KV views (B, nh, N, hs) per attention layer (pi_phi blocks, then f_theta)."""
        B, N, _ = kv.shape
        out, start = [], 0
        for nh, hs in self.kv_parts:
            width = nh * hs
            k = kv[..., start : start + width].view(B, N, nh, hs).transpose(1, 2)
            v = kv[..., start + width : start + 2 * width].view(B, N, nh, hs).transpose(1, 2)
            out.append(KV(k, v))
            start += 2 * width
        return out

    def context(self, ctx, donate: bool = False) -> FusedContext:
        """From a ReasoningContext (keys/values already projected); donate: see AVAModel.reason."""
        w, b = self.head_p
        B, N = ctx.bias.shape[0], ctx.bias.shape[-1]
        rows = torch.cat([ctx.bias.reshape(B, N), torch.addmm(b, ctx.obs.pooled, w).to(ctx.bias.dtype)], 1)
        kv = ctx.kv
        if kv is not None and kv.is_inference() and not torch.is_inference_mode_enabled():
            kv = None  # encoded under inference_mode, reasoned outside it: no in-place compaction, select copies
        return FusedContext(kv, ctx.policy_kv, ctx.transition_kv, rows, N, None if donate else [])

    def split(self, fctx: FusedContext, z: torch.Tensor, perm: torch.Tensor, n_keep: int) -> tuple:
        """At an exit, rows reordered by perm (live first): (live z, exited z, exited rows' context, pending)."""
        zp = z.index_select(0, perm)
        live_rows, gone = fctx.split(perm, n_keep)
        return zp[:n_keep], zp[n_keep:], gone, live_rows

    def compact(
        self,
        fctx: FusedContext,
        pending: torch.Tensor,
        pre: torch.Tensor,
        keep: torch.Tensor,
        dst_t: torch.Tensor,
        dst: list[int],
        src: list[int],
    ) -> tuple[FusedContext, torch.Tensor]:
        """After the exited rows were decoded: the live rows' context and pre-activations."""
        return fctx.compact(pending, keep, dst_t, dst, src), pre.index_select(0, keep)

    def restore(self, fctx: FusedContext) -> None:
        fctx.restore()

    def init_latent(self, ctx) -> torch.Tensor:
        """z_0 = init(pooled o~), AVAModel.init_latent."""
        w0, b0, approximate, w1, b1 = self.init
        return torch.addmm(b1, F.gelu(torch.addmm(b0, ctx.obs.pooled, w0), approximate=approximate), w1)

    def pre(self, z: torch.Tensor) -> torch.Tensor:
        """Every linear map of z at once: (B, Dz) -> (B, gate_hidden + W + width + 3 Dz)."""
        return torch.addmm(self.z_b, z, self.z_w)

    def gate(self, z: torch.Tensor, pre: torch.Tensor) -> torch.Tensor:
        """g_omega(z) (B,) from z and its pre-activations."""
        w2, b2 = self.gate2
        wo, bo = self.gate_out
        h = torch.addmm(b2, F.relu(pre[:, : self.z_split[0]]), w2).add_(z)
        return torch.sigmoid(torch.addmm(bo, h, wo)).squeeze(-1)

    def step(self, z: torch.Tensor, pre: torch.Tensor, fctx: FusedContext) -> tuple[torch.Tensor, torch.Tensor]:
        """z_{k+1} and its pre-activations from z_k and pre(z_k): AVAModel.step with u = mean."""
        B, Dz = z.shape
        _, x, q_t, gh = pre.split(self.z_split, dim=-1)
        for b, kv in zip(self.blocks, fctx.policy_kv, strict=True):  # pi_phi's blocks, query z only
            q = torch.addmm(b.q_b, F.layer_norm(x, b.n1_w.shape, b.n1_w, b.n1_b, b.n1_eps), b.q_w)
            y = F.scaled_dot_product_attention(q.view(B, b.heads, 1, b.head_size), kv.k, kv.v, attn_mask=fctx.bias)
            x = torch.addmm(b.out_b, y.view(B, -1), b.out_w).add_(x)
            h = F.relu(torch.addmm(b.mlp0_b, F.layer_norm(x, b.n2_w.shape, b.n2_w, b.n2_b, b.n2_eps), b.mlp0_w))
            x = torch.addmm(b.mlp2_b, h, b.mlp2_w).add_(x)
        nw, nb, ne = self.norm
        xu = torch.addmm(self.x_b, F.layer_norm(x, nw.shape, nw, nb, ne), self.x_w)  # (B, 4 Dz)
        nh, hs = self.t_heads
        y = F.scaled_dot_product_attention(
            q_t.reshape(B, nh, 1, hs), fctx.transition_kv.k, fctx.transition_kv.v, attn_mask=fctx.bias
        ).view(B, -1)
        gi = torch.addmm(xu[:, : 3 * Dz], y, self.ctx_w)  # GRU input-side gates (B, 3 Dz)
        rz = torch.sigmoid(gi[:, : 2 * Dz] + gh[:, : 2 * Dz])
        n = torch.tanh(torch.addcmul(gi[:, 2 * Dz :], rz[:, :Dz], gh[:, 2 * Dz :]))
        h = torch.lerp(n, z, rz[:, Dz:])  # GRU: (1 - r_z) n + r_z z
        w1, b1 = self.a1
        alpha = torch.sigmoid(torch.addmm(b1, F.gelu(xu[:, 3 * Dz :], approximate=self.alpha_gelu), w1))
        z = torch.lerp(z, h, alpha)  # z + (h - z) * alpha
        return z, self.pre(z)

    @property
    def adapts(self) -> bool:
        """Whether exits decode a per-depth corrected latent (an exit adapter)."""
        return self.model.exit_adapter is not None

    def exit_latent(self, z: torch.Tensor, depth: int) -> torch.Tensor:
        """AVAModel.exit_latent (an exit adapter is a few small matmuls at an exit: run as modules)."""
        return self.model.exit_latent(z, depth)

    def act(self, z: torch.Tensor, fctx: FusedContext) -> torch.Tensor:
        """The action head's deterministic chunk (B, H, A), in normalised action space."""
        h = torch.addmm(fctx.head_pre, z, self.head_z)
        for w, b in self.head_rest:
            h = torch.addmm(b, h.relu_(), w)
        B = z.shape[0]
        if self.head_kind == "bins":
            return h.view(B, *self.head_shape, -1).softmax(-1) @ self.centers
        return h.view(B, *self.head_shape)
