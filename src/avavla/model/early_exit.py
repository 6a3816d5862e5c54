"""The inference reasoning loop with per-sample early exit: synchronous and dynamic batching.

Both loops take an *iteration* object: `FusedReasoner` (model/fused.py, no autograd) or
`ModuleIteration` below (the nn.Modules, autograd-capable). Per iteration they pay for the step,
the gate, one comparison and one device sync (the exit test needs it); everything else that
only builds the result (latents, depths, the score table) is recorded as Python lists and
assembled once at the end, after the last sample left.

Dynamic batching keeps the rows still reasoning a prefix of the per-row buffers: when samples
exit they are decoded at once (`on_exit`) and the live rows past the new length move into the
slots the exited rows left before it, so a compaction copies a few rows, not every row that stays.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from avavla.model.exit_gate import exit_now

# on_exit(rows, z, actions, steps): batch rows (B_exit,), their latents, their decoded chunks
# (normalised), and the iterations each ran (a list of ints)
OnExit = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, list], None]


@dataclass
class ReasoningResult:
    z: torch.Tensor  # (B, Dz) the latent each sample exited with
    steps: torch.Tensor  # (B,) long, iterations each sample ran
    exit_scores: torch.Tensor  # (B, max_steps) g_omega after each iteration, nan where not run


class ExitRecord:
    """The exit rule of one loop and what it recorded, assembled into a ReasoningResult at the end."""

    def __init__(self, z0: torch.Tensor, max_steps: int, tau: float, min_steps: int, forced: torch.Tensor | None):
        self.B, self.device, self.dtype, self.Dz = z0.shape[0], z0.device, z0.dtype, z0.shape[1]
        self.max_steps, self.tau, self.min_steps = max_steps, tau, min_steps
        self.forced = None if forced is None else [int(f) for f in torch.as_tensor(forced).flatten().tolist()]
        if self.forced is not None and len(self.forced) != self.B:
            raise ValueError(f"exit_at has {len(self.forced)} entries; expected one exit depth per sample ({self.B})")
        self.steps = [0] * self.B
        self.exited: list[tuple[list[int] | None, torch.Tensor]] = []  # (batch rows or None = all, z)
        self.score_log: list[tuple[list[int] | None, torch.Tensor]] = []  # per iteration

    def exits(self, score: torch.Tensor, forced: list[int] | None, k: int) -> list[bool]:
        """Which rows stop after iteration k (0-based): the gate's rule, or the forced depths.

        Forced depths (benchmarks on an uncalibrated gate) still pay for the gate's test, so a
        scheduled run costs what a gated one does.
        """
        flags = exit_now(score, k, self.tau, self.min_steps, self.max_steps).tolist()
        if forced is None or k + 1 >= self.max_steps:
            return flags
        return [f <= k + 1 for f in forced]

    def result(self) -> ReasoningResult:
        final = torch.empty(self.B, self.Dz, dtype=self.dtype, device=self.device)
        for rows, z in self.exited:
            if rows is None:
                final = z
            else:
                final.index_copy_(0, torch.tensor(rows, device=self.device), z)
        scores = torch.full((self.B, self.max_steps), float("nan"), device=self.device)
        for k, (rows, score) in enumerate(self.score_log):
            if rows is None:
                scores[:, k] = score
            else:
                scores[torch.tensor(rows, device=self.device), k] = score
        return ReasoningResult(final, torch.tensor(self.steps, device=self.device), scores)


def run_synchronous(it, c, z: torch.Tensor, rec: ExitRecord, on_exit: OnExit | None) -> ReasoningResult:
    """The whole batch runs until its slowest sample exits; each sample keeps the latent it exited with."""
    pre, B = it.pre(z), z.shape[0]
    history, running = [], B
    for k in range(rec.max_steps):
        z, pre = it.step(z, pre, c)
        score = it.gate(z, pre).float()
        history.append(z)
        flags = rec.exits(score, rec.forced, k)
        for i, f in enumerate(flags):
            if f and not rec.steps[i]:
                rec.steps[i] = k + 1
                running -= 1
        rec.score_log.append((None, score))
        if running == 0:
            break
    depth = torch.tensor(rec.steps, device=z.device)
    final = exit_rows(it, torch.stack(history, 1)[torch.arange(B, device=z.device), depth - 1], rec.steps)  # (B, Dz)
    rec.exited.append((None, final))
    result = rec.result()
    result.exit_scores = result.exit_scores.masked_fill(
        torch.arange(rec.max_steps, device=z.device)[None] >= depth[:, None], float("nan")
    )
    if on_exit is not None:
        on_exit(torch.arange(B, device=z.device), final, it.act(final, c), list(rec.steps))
    return result


def exit_rows(it, z: torch.Tensor, depths: list[int]) -> torch.Tensor:
    """Each row of z (B, Dz) as decoded at the depth it exited after (it.exit_latent; the identity
    without an exit adapter)."""
    if not it.adapts:
        return z
    out = z.clone()
    for d in set(depths):
        idx = torch.tensor([i for i, s in enumerate(depths) if s == d], device=z.device)
        out.index_copy_(0, idx, it.exit_latent(z.index_select(0, idx), d).to(out.dtype))
    return out


def run_dynamic(it, c, z: torch.Tensor, rec: ExitRecord, on_exit: OnExit | None) -> ReasoningResult:
    """Exited samples are decoded at once and leave the batch; the rest go on with fewer rows."""
    try:
        return _dynamic(it, c, z, rec, on_exit)
    finally:
        it.restore(c)  # the caller's keys/values back in their order, even if on_exit raised


def _dynamic(it, c, z: torch.Tensor, rec: ExitRecord, on_exit: OnExit | None) -> ReasoningResult:
    device = z.device
    pre, forced = it.pre(z), rec.forced
    active = list(range(z.shape[0]))  # batch index of each row still reasoning
    for k in range(rec.max_steps):
        z, pre = it.step(z, pre, c)
        score = it.gate(z, pre).float()
        flags = rec.exits(score, forced, k)
        n = len(flags)
        rec.score_log.append((None if n == rec.B else active, score))
        gone = [i for i in range(n) if flags[i]]
        if not gone:
            continue
        for i in gone:
            rec.steps[active[i]] = k + 1
        if len(gone) == n:  # every row left: nothing to select
            z = it.exit_latent(z, k + 1)
            rec.exited.append((None if n == rec.B else active, z))
            if on_exit is not None:
                on_exit(torch.tensor(active, device=device), z, it.act(z, c), [k + 1] * n)
            break
        # perm: the live rows first (those at or past n_keep fill the exited slots before it), then
        # the exited rows
        n_keep = n - len(gone)
        dst = [i for i in gone if i < n_keep]
        src = [i for i in range(n_keep, n) if not flags[i]]
        order = list(range(n_keep))
        for d, s in zip(dst, src, strict=True):
            order[d] = s
        rows = [active[i] for i in gone]
        packed = torch.tensor(order + gone + rows, device=device)  # one host-to-device copy for all indices
        perm, rows_t = packed[:n], packed[n:]
        z, z_out, c_out, pending = it.split(c, z, perm, n_keep)
        z_out = it.exit_latent(z_out, k + 1)
        rec.exited.append((rows, z_out))
        if on_exit is not None:  # the exited rows' actions go out before the rest is compacted
            on_exit(rows_t, z_out, it.act(z_out, c_out), [k + 1] * len(gone))
        keep = perm[:n_keep]  # dst (a prefix of the sorted `gone`) follows it in perm
        c, pre = it.compact(c, pending, pre, keep, perm[n_keep : n_keep + len(dst)], dst, src)
        active = [active[i] for i in order]
        forced = None if forced is None else [forced[i] for i in order]
    return rec.result()


class ModuleIteration:
    """The reference iteration through the nn.Modules (autograd-capable), FusedReasoner's interface."""

    def __init__(self, model):
        self.model = model

    def context(self, ctx, donate: bool = False):
        return ctx

    def init_latent(self, ctx) -> torch.Tensor:
        return self.model.init_latent(ctx)

    def pre(self, z: torch.Tensor) -> None:
        return None

    def step(self, z: torch.Tensor, pre: None, ctx) -> tuple[torch.Tensor, None]:
        return self.model.step(z, ctx).z, None

    def gate(self, z: torch.Tensor, pre: None) -> torch.Tensor:
        return self.model.exit_gate(z)

    def act(self, z: torch.Tensor, ctx) -> torch.Tensor:
        return self.model.act(z, ctx).mean

    @property
    def adapts(self) -> bool:
        """Whether exits decode a per-depth corrected latent (an exit adapter)."""
        return self.model.exit_adapter is not None

    def exit_latent(self, z: torch.Tensor, depth: int) -> torch.Tensor:
        return self.model.exit_latent(z, depth)

    def split(self, ctx, z: torch.Tensor, perm: torch.Tensor, n_keep: int) -> tuple:
        gone = perm[n_keep:]
        return z.index_select(0, perm[:n_keep]), z.index_select(0, gone), ctx.select(gone), None

    def compact(
        self, ctx, pending: None, pre: None, keep: torch.Tensor, dst_t: torch.Tensor, dst: list[int], src: list[int]
    ) -> tuple:
        return ctx.select(keep), None

    def restore(self, ctx) -> None:
        pass  # selections copy; the caller's context is never changed


class AgreementIteration:
    """DeeR-VLA's exit rule (Yue et al., 2024) in place of the gate g_omega: after iteration k a
    sample scores 1 when the first n_exec actions decoded from z_k lie within eta (inf-norm) of
    those decoded from z_(k-1), else 0 (exit when score > tau, tau in [0, 1)). Each iteration
    pays an action-head pass. Used with the synchronous loop, whose rows never reorder, so the
    previous actions stay aligned with their samples."""

    def __init__(self, it, eta: float, n_exec: int):
        self.it, self.eta, self.n_exec = it, eta, n_exec
        self.c, self.prev = None, None

    def context(self, ctx, donate: bool = False):
        self.c, self.prev, self.depth = self.it.context(ctx, donate), None, 0
        return self.c

    def init_latent(self, ctx) -> torch.Tensor:
        return self.it.init_latent(ctx)

    def pre(self, z: torch.Tensor):
        return self.it.pre(z)

    def step(self, z: torch.Tensor, pre, c):
        return self.it.step(z, pre, c)

    def gate(self, z: torch.Tensor, pre) -> torch.Tensor:
        self.depth += 1  # once per iteration: the synchronous loop scores every row each time
        a = self.it.act(self.it.exit_latent(z, self.depth), self.c)[:, : self.n_exec]  # (B, n_exec, A) if it exits
        if self.prev is None:
            score = torch.zeros(z.shape[0], device=z.device)
        else:
            score = ((a - self.prev).abs().flatten(1).amax(-1) <= self.eta).float()
        self.prev = a
        return score

    def act(self, z: torch.Tensor, c) -> torch.Tensor:
        return self.it.act(z, c)

    @property
    def adapts(self) -> bool:
        return self.it.adapts

    def exit_latent(self, z: torch.Tensor, depth: int) -> torch.Tensor:
        return self.it.exit_latent(z, depth)

    def restore(self, c) -> None:
        self.it.restore(c)
