"""AVAModel: encoder psi, latent init, reasoning loop (pi_phi + f_theta + g_omega), action head, critic.

One control step (DESIGN.md section 1):
    o~ = psi(obs); z_0 = init(o~)
    for k < K: u_k ~ pi_phi(. | z_k, o~); z_{k+1} = z_k + g_theta(z_k, o~, u_k); stop if g_omega(z_{k+1}) > tau
    a ~ pi_psi(. | z_final, o~)
`reason` is the inference loop with per-sample early exit; `unroll` the fixed-depth loop training uses.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from avavla.config import AVAConfig
from avavla.model.action_head import ActionHead, ActionOutput
from avavla.model.attention import KV
from avavla.model.critic import Critic
from avavla.model.encoder import EncodedObs, MultimodalEncoder
from avavla.model.exit_gate import ExitGate, exit_now
from avavla.model.reasoning_policy import ReasoningPolicy, gaussian_entropy, gaussian_log_prob
from avavla.model.transition import Transition

U_MODES = ("mean", "sample", "zero")
OnExit = Callable[[torch.Tensor, torch.Tensor, "ReasoningContext"], None]


@dataclass
class ReasoningContext:
    """Everything an iteration reads from o~, projected once per control step."""

    obs: EncodedObs
    bias: torch.Tensor  # (B, 1, 1, N)
    policy_kv: list[KV]
    transition_kv: KV

    def select(self, idx: torch.Tensor) -> ReasoningContext:
        return ReasoningContext(self.obs.select(idx), self.bias.index_select(0, idx),
                                [kv.select(idx) for kv in self.policy_kv], self.transition_kv.select(idx))


@dataclass
class StepOut:
    z: torch.Tensor  # (B, Dz) z_{k+1}
    dz: torch.Tensor  # (B, Dz)
    u: torch.Tensor  # (B, U) the update action taken
    u_mean: torch.Tensor  # (B, U)
    u_log_std: torch.Tensor | None  # (B, U); None for greedy (mean) inference steps

    @property
    def log_prob(self) -> torch.Tensor:
        return gaussian_log_prob(self.u, self.u_mean, self.u_log_std)

    @property
    def entropy(self) -> torch.Tensor:
        return gaussian_entropy(self.u_log_std)


@dataclass
class ReasoningResult:
    z: torch.Tensor  # (B, Dz) the latent each sample exited with
    steps: torch.Tensor  # (B,) long, iterations each sample ran
    exit_scores: torch.Tensor  # (B, max_steps) g_omega after each iteration, nan where not run


class AVAModel(nn.Module):
    def __init__(self, cfg: AVAConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = MultimodalEncoder(cfg)
        self.init = nn.Sequential(nn.Linear(cfg.d_model, cfg.latent_dim), nn.GELU(), nn.Linear(cfg.latent_dim, cfg.latent_dim))
        self.reasoning_policy = ReasoningPolicy(cfg)
        self.transition = Transition(cfg)
        self.exit_gate = ExitGate(cfg)
        self.action_head = ActionHead(cfg)
        self.critic = Critic(cfg)

    def context(self, obs: EncodedObs) -> ReasoningContext:
        return ReasoningContext(obs, obs.attn_bias, self.reasoning_policy.project(obs.tokens),
                                self.transition.project(obs.tokens))

    def init_latent(self, ctx: ReasoningContext) -> torch.Tensor:
        return self.init(ctx.obs.pooled)  # (B, Dz)

    def step(self, z: torch.Tensor, ctx: ReasoningContext, u_mode: str = "mean", u: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> StepOut:
        """One reasoning iteration. `u` given: evaluate that update (PPO); else choose by u_mode."""
        if u is None and u_mode == "zero":  # Stage 1: pi_phi is silent, skip its forward pass
            u = z.new_zeros(z.shape[0], self.cfg.update_dim)
            dz = self.transition(z, u, ctx.transition_kv, ctx.bias)
            return StepOut(z + dz, dz, u, u, u)
        greedy = u is None and u_mode == "mean"
        mean, log_std = self.reasoning_policy(z, ctx.policy_kv, ctx.bias, with_std=not greedy)
        if u is None:
            if u_mode == "mean":
                u = mean
            elif u_mode == "sample":  # reparameterised: gradients reach mean and log_std
                noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
                u = mean + log_std.exp() * noise
            else:
                raise ValueError(f"u_mode={u_mode!r}; expected one of {U_MODES}")
        dz = self.transition(z, u, ctx.transition_kv, ctx.bias)
        return StepOut(z + dz, dz, u, mean, log_std)

    def unroll(self, ctx: ReasoningContext, n_steps: int, u_mode: str = "mean",
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, list[StepOut]]:
        """Fixed-depth loop over the whole batch: z_0 and the n_steps iterations."""
        z0 = self.init_latent(ctx)
        steps, z = [], z0
        for _ in range(n_steps):
            steps.append(self.step(z, ctx, u_mode, generator=generator))
            z = steps[-1].z
        return z0, steps

    def act(self, z: torch.Tensor, ctx: ReasoningContext) -> ActionOutput:
        return self.action_head(z, ctx.obs.pooled)

    def reason(self, ctx: ReasoningContext, tau: float, min_steps: int, max_steps: int, dynamic: bool = True,
               exit_at: torch.Tensor | None = None, on_exit: OnExit | None = None) -> ReasoningResult:
        """Inference loop with per-sample early exit (mean u).

        dynamic=True compacts the batch as samples exit, so each iteration costs only the samples
        still reasoning; dynamic=False is synchronous execution (the whole batch runs until its
        slowest sample exits; each sample keeps the latent it exited with), the baseline of the
        paper's "Inference Optimization". exit_at (B,) forces each sample's exit depth while the gate
        is still evaluated, so benchmarks can fix an exit distribution on an untrained model.
        on_exit(rows, z, ctx) is called as samples exit (dynamic mode), so their actions can be
        decoded and sent at once while the rest keep reasoning (per-sample latency).
        """
        z = self.init_latent(ctx)
        B = z.shape[0]
        exit_at = None if exit_at is None else exit_at.to(z.device)
        final, steps = torch.empty_like(z), torch.zeros(B, dtype=torch.long, device=z.device)
        active = torch.arange(B, device=z.device)  # original batch index of each sample still reasoning
        trace = []  # (rows, scores) per iteration, written into a table once at the end

        def exits(score: torch.Tensor, rows: torch.Tensor, k: int) -> torch.Tensor:
            if exit_at is None:
                return exit_now(score, k, tau, min_steps, max_steps)
            return (exit_at[rows] <= k + 1) | (k + 1 >= max_steps)

        for k in range(max_steps):
            z = self.step(z, ctx).z
            score = self.exit_gate(z)  # (B_active,) dynamic, (B,) synchronous
            if dynamic:
                done = exits(score, active, k)
                trace.append((active, score))
                if done.any():
                    final[active[done]], steps[active[done]] = z[done], k + 1
                    if on_exit is not None:
                        idx = done.nonzero().squeeze(1)
                        on_exit(active[idx], z[idx], ctx.select(idx))
                    keep = (~done).nonzero().squeeze(1)
                    if keep.numel() == 0:
                        break
                    active, z, ctx = active[keep], z[keep], ctx.select(keep)
            else:
                running = steps == 0
                done = exits(score, active, k) & running
                trace.append((active[running], score[running]))
                final[done], steps[done] = z[done], k + 1
                if not (steps == 0).any():
                    break
        return ReasoningResult(final, steps, self._score_table(trace, B, max_steps, z.device))

    @staticmethod
    def _score_table(trace: list, B: int, max_steps: int, device) -> torch.Tensor:
        scores = torch.full((B, max_steps), float("nan"), device=device)
        for k, (rows, score) in enumerate(trace):
            scores[rows, k] = score.float()
        return scores
