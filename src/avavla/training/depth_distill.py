"""Stage 4's optional first step: distil every depth's executed actions onto the full-depth ones.

After Stage 3 the early depths lag the last one: RL moved the action the policy executes at full
depth, and the actions an early exit would execute still sit nearer the warmup's. On training seed
2's peg-insert RL policy the executed actions of depth 1 deviate from depth 6's by more than 0.05
(normalised units) on 43% of its own closed-loop states, and every exit rule that halved the
reasoning cost 3-6 points of success (issue 9, docs/results.md). `calibrate.distill_steps` > 0
regresses z_1..z_K's executed actions (mean u, as inference runs) onto the full-depth actions of
the policy Stage 4 starts from, on the gate's training frames, before the gate is labelled and
trained. The targets are that policy's own decisions, not demonstrations, so what it learnt in
Stage 3 is what the early depths are taught; the full depth is in the loss too, which limits how
far it moves, but it does move: its closed-loop success fell 3.0 and 11.0 points on two RL policies
(docs/results.md, "Exit on the RL policy"), so measure the distilled policy at full depth. The
encoder stays frozen (its tokens are computed without grad); the reasoning modules and the action
head are tuned; the exit gate and the critic are not touched.
"""

from __future__ import annotations

import torch

from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.training.config import CalibrateConfig
from avavla.training.run import StageRun, clip_and_step

FROZEN = ("encoder.", "exit_gate.", "critic.")  # parameter prefixes the distillation leaves alone


def depth_actions(policy: AVAPolicy, batch: dict, grad: bool) -> torch.Tensor:
    """(B, K, n_action_steps, A): the executed actions each depth's latent decodes to (mean u)."""
    obs = check_observation(batch, policy.config, batched=True)
    model, n_exec = policy.model, policy.config.n_action_steps
    with policy._autocast():
        with torch.no_grad():
            tokens = policy.encode_obs(obs, carried=False)
        with torch.set_grad_enabled(grad):
            ctx = model.context(tokens)
            _, steps = model.unroll(ctx, policy.max_steps, u_mode="mean")
            return torch.stack([model.act(s.z, ctx).mean[:, :n_exec] for s in steps], dim=1).float()


def trained_parameters(policy: AVAPolicy) -> list[torch.nn.Parameter]:
    return [p for name, p in policy.model.named_parameters() if not name.startswith(FROZEN) and p.requires_grad]


def distill_depths(
    policy: AVAPolicy, batches: list[dict], cfg: CalibrateConfig, run: StageRun | None = None, seed: int = 0
) -> dict:
    """cfg.distill_steps Adam steps of mean_k ||a_k - a_K^start||^2 over the executed actions, one of
    `batches` at a time drawn at random; the targets a_K^start are computed first, without grad.
    Returns the first and last losses and the mean deviation of each depth from the targets after."""
    if not batches:
        raise ValueError("calibrate.distill_steps > 0 needs frames to distil on; the loader yielded none")
    was_training = policy.training
    policy.eval()  # no dropout: the latents inference will see
    targets = [depth_actions(policy, b, grad=False)[:, -1] for b in batches]
    params = trained_parameters(policy)
    optimizer = torch.optim.Adam(params, lr=cfg.distill_lr)
    generator = torch.Generator().manual_seed(seed)
    bar = run.progress(cfg.distill_steps) if run is not None else None
    first = last = float("nan")
    try:
        for step in range(1, cfg.distill_steps + 1):
            i = int(torch.randint(len(batches), (1,), generator=generator))
            loss = (depth_actions(policy, batches[i], grad=True) - targets[i][:, None]).pow(2).mean()
            loss.backward()
            grad_norm = clip_and_step(optimizer, params, max_norm=1.0)
            first = loss.item() if step == 1 else first
            last = loss.item()
            if bar is not None:
                bar.update(1)
            if run is not None and (step % cfg.log_every == 0 or step == cfg.distill_steps):
                run.log(step, {"distill/loss": last, "distill/grad_norm": grad_norm})
    finally:
        if bar is not None:
            bar.close()
        policy.model.invalidate_inference_cache()
        policy.train(was_training)
    after = torch.cat(
        [(depth_actions(policy, b, grad=False) - t[:, None]).abs().amax((-1, -2)) for b, t in zip(batches, targets)]
    )  # (N, K) inf-norm deviation of each depth's executed actions from the starting full depth's
    return {"steps": cfg.distill_steps, "first_loss": first, "last_loss": last, "deviation": after.mean(0).tolist()}
