"""AVAModel: encoder psi, latent init, reasoning loop (pi_phi + f_theta + g_omega), action head, critic.

One control step (docs/architecture.md, section 1):
    o~ = psi(obs); z_0 = init(o~)
    for k < K: u_k ~ pi_phi(. | z_k, o~); z_{k+1} = z_k + g_theta(z_k, o~, u_k); stop if g_omega(z_{k+1}) > tau
    a ~ pi_psi(. | z_final, o~)
`reason` is the inference loop with per-sample early exit; `unroll` the fixed-depth loop training uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from avavla.config import AVAConfig
from avavla.model.action_head import ActionHead, ActionOutput
from avavla.model.attention import KV
from avavla.model.critic import Critic
from avavla.model.early_exit import (
    AgreementIteration,
    ExitRecord,
    ModuleIteration,
    OnExit,
    ReasoningResult,
    run_dynamic,
    run_synchronous,
)
from avavla.model.encoder import EncodedObs, MultimodalEncoder
from avavla.model.exit_adapter import ExitAdapter
from avavla.model.exit_gate import ExitGate
from avavla.model.fused import FusedReasoner
from avavla.model.reasoning_policy import ReasoningPolicy, gaussian_entropy, gaussian_log_prob
from avavla.model.transition import Transition

U_MODES = ("mean", "sample", "zero")


@dataclass
class ReasoningContext:
    """Everything an iteration reads from o~, projected once per control step."""

    obs: EncodedObs
    bias: torch.Tensor  # (B, 1, 1, N)
    policy_kv: list[KV]
    transition_kv: KV
    kv: torch.Tensor | None = None  # (B, N, S) buffer the KVs view into (fused projection), else None
    donated: bool = False  # given to a reason(donate=True), whose compactions reordered kv in place

    def check_usable(self) -> None:
        if self.donated:
            raise ValueError(
                "this ReasoningContext was donated to reason(donate=True), which reordered its "
                "keys/values; encode the observation again to reason on it"
            )

    def select(self, idx: torch.Tensor) -> ReasoningContext:
        self.check_usable()
        return ReasoningContext(
            self.obs.select(idx),
            self.bias.index_select(0, idx),
            [kv.select(idx) for kv in self.policy_kv],
            self.transition_kv.select(idx),
        )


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


class AVAModel(nn.Module):
    def __init__(self, cfg: AVAConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = MultimodalEncoder(cfg)
        self.init = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.latent_dim),
            nn.GELU(approximate="tanh"),
            nn.Linear(cfg.latent_dim, cfg.latent_dim),
        )  # tanh GELU: see transition.py
        self.reasoning_policy = ReasoningPolicy(cfg)
        self.transition = Transition(cfg)
        self.exit_gate = ExitGate(cfg)
        self.action_head = ActionHead(cfg)
        self.critic = Critic(cfg)
        self.exit_adapter = ExitAdapter(cfg) if cfg.exit_adapter_hidden else None
        self._fused = FusedReasoner(self)  # prepared inference weights, rebuilt when parameters change
        self.register_load_state_dict_post_hook(lambda module, keys: module._fused.invalidate())

    def invalidate_inference_cache(self) -> None:
        """Rebuild the fused inference weights on next use (after edits the version counter misses)."""
        self._fused.invalidate()

    def train(self, mode: bool = True):
        self._fused.invalidate()
        return super().train(mode)

    def _apply(self, fn, *args, **kwargs):
        self._fused.invalidate()  # .to(device / dtype) may give parameters new storage or new objects
        return super()._apply(fn, *args, **kwargs)

    def context(self, obs: EncodedObs) -> ReasoningContext:
        """Project o~'s keys/values for every attention layer once (one fused matmul without grad)."""
        if self._fuse():
            kv, views = self._fused.refresh().project(obs.tokens)
            return ReasoningContext(obs, obs.attn_bias, views[:-1], views[-1], kv)
        return ReasoningContext(
            obs, obs.attn_bias, self.reasoning_policy.project(obs.tokens), self.transition.project(obs.tokens)
        )

    def _fuse(self) -> bool:
        return self.cfg.fused_inference and not torch.is_grad_enabled()

    def init_latent(self, ctx: ReasoningContext) -> torch.Tensor:
        return self.init(ctx.obs.pooled)  # (B, Dz)

    def step(
        self,
        z: torch.Tensor,
        ctx: ReasoningContext,
        u_mode: str = "mean",
        u: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> StepOut:
        """One reasoning iteration. `u` given: evaluate that update (PPO); else choose by u_mode."""
        ctx.check_usable()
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

    def unroll(
        self, ctx: ReasoningContext, n_steps: int, u_mode: str = "mean", generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, list[StepOut]]:
        """Fixed-depth loop over the whole batch: z_0 and the n_steps iterations."""
        z0 = self.init_latent(ctx)
        steps, z = [], z0
        for _ in range(n_steps):
            steps.append(self.step(z, ctx, u_mode, generator=generator))
            z = steps[-1].z
        return z0, steps

    def act(self, z: torch.Tensor, ctx: ReasoningContext, depth: int | None = None) -> ActionOutput:
        """The action head on z; with `depth` (the iterations z ran), what an exit there executes: through
        the exit adapter where the model has one (exit_latent). The loops pass latents already corrected."""
        return self.action_head(z if depth is None else self.exit_latent(z, depth), ctx.obs.pooled)

    def exit_latent(self, z: torch.Tensor, depth: int) -> torch.Tensor:
        """The latent the action head decodes for samples exiting after `depth` iterations: z itself, or
        with an exit adapter (cfg.exit_adapter_hidden) its per-depth correction (model/exit_adapter.py)."""
        return z if self.exit_adapter is None else self.exit_adapter(z, depth)

    def add_exit_adapter(self, hidden: int, generator: torch.Generator | None = None) -> None:
        """Give the model an identity-initialised exit adapter of this hidden width (Stage 4's
        calibrate.distill_adapter), on the model's device; cfg gains exit_adapter_hidden."""
        if self.exit_adapter is not None:
            if self.cfg.exit_adapter_hidden != hidden:
                raise ValueError(
                    f"the model already has an exit adapter of hidden width {self.cfg.exit_adapter_hidden}, "
                    f"not {hidden}; distil with calibrate.distill_adapter={self.cfg.exit_adapter_hidden}"
                )
            return
        self.cfg = self.cfg.with_overrides({"exit_adapter_hidden": int(hidden)})
        ref = self.action_head.trunk[0].weight
        self.exit_adapter = ExitAdapter(self.cfg, generator).to(device=ref.device, dtype=ref.dtype)

    def decode(self, z: torch.Tensor, ctx: ReasoningContext) -> torch.Tensor:
        """The action head's deterministic chunk (B, H, A) in normalised space (fused without autograd)."""
        it = self._iteration()
        return it.act(z, it.context(ctx))

    def _iteration(self) -> FusedReasoner | ModuleIteration:
        if self._fuse():
            return self._fused.refresh()
        return ModuleIteration(self)

    def reason(
        self,
        ctx: ReasoningContext,
        tau: float,
        min_steps: int,
        max_steps: int,
        dynamic: bool = True,
        exit_at: torch.Tensor | None = None,
        on_exit: OnExit | None = None,
        donate: bool = False,
    ) -> ReasoningResult:
        """Inference loop with per-sample early exit (mean u).

        dynamic=True compacts the batch as samples exit, so each iteration costs only the samples
        still reasoning; dynamic=False is synchronous execution (the whole batch runs until its
        slowest sample exits; each sample keeps the latent it exited with), the baseline of the
        paper's "Inference Optimization". exit_at (B,) forces each sample's exit depth while the gate
        is still evaluated, so benchmarks can fix an exit distribution on an untrained model.
        With cfg.exit_rule="agreement" the gate is replaced by DeeR-VLA's rule (successive depths'
        executed actions within cfg.agreement_eta), run synchronously; tau is then unused.
        on_exit(rows, z, actions, steps): with dynamic=True the samples that exit are decoded at once and
        reported while the rest keep reasoning (the paper's "immediately proceed to action
        generation"; a server can answer them early); synchronous mode decodes and reports the
        whole batch once at the end. Without grad the iteration runs fused (model/fused.py); the
        loops are in model/early_exit.py.
        donate=True hands ctx's key/value buffer to the loop (JAX's buffer donation): compaction
        reorders it in place instead of keeping undo copies of the rows it overwrites. Later
        reasoning on ctx raises; decoding from it (`decode`) still works. Callers that encode
        for this one call (AVAPolicy, servers) donate.
        """
        ctx.check_usable()
        if not 1 <= min_steps <= max_steps:
            raise ValueError(f"need 1 <= min_steps <= max_steps, got min_steps={min_steps}, max_steps={max_steps}")
        it = self._iteration()
        if self.cfg.exit_rule == "agreement":  # scores are 0/1 agreement flags; rows must not reorder
            it, dynamic, tau = AgreementIteration(it, self.cfg.agreement_eta, self.cfg.n_action_steps), False, 0.5
        c = it.context(ctx, donate=donate and dynamic)
        ctx.donated = donate and dynamic and ctx.kv is not None and it is self._fused
        z = it.init_latent(ctx)
        record = ExitRecord(z, max_steps, tau, min_steps, exit_at)
        return (run_dynamic if dynamic else run_synchronous)(it, c, z, record, on_exit)
