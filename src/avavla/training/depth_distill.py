"""Stage 4's optional first step: distil every depth's executed actions onto the full-depth ones.

After Stage 3 the early depths lag the last one: RL moved the action the policy executes at full
depth, and the actions an early exit would execute still sit nearer the warmup's. On training seed
2's peg-insert RL policy the executed actions of depth 1 deviate from depth 6's by more than 0.05
(normalised units) on 43% of its own closed-loop states, and every exit rule that halved the
reasoning cost 3-6 points of success (issue 9, docs/results.md). `calibrate.distill_steps` > 0
regresses z_1..z_K's executed actions (mean u, as inference runs) onto the full-depth actions of
the policy Stage 4 starts from, on the gate's training frames, before the gate is labelled and
trained. The targets are that policy's own decisions, not demonstrations, so what it learnt in
Stage 3 is what the early depths are taught; the full depth is in the loss too, but it moves on
states it was not fitted on: with 400 steps its closed-loop success fell 3.0 and 11.0 points on two
RL policies, with 100 steps the second held (docs/results.md, "Exit on the RL policy"). So one episode
in three of each task's gate frames is held out of the distillation, and every `distill_check_every` steps
the share of those frames whose full-depth executed actions moved by more than risk_epsilon from the
starting policy's is measured; past `distill_max_drift` the distillation returns to its last check
within budget and stops. The encoder stays frozen (its tokens are computed without grad); the
reasoning modules and the action head are tuned; the exit gate and the critic are not touched.

With `calibrate.distill_adapter` > 0 only a per-depth exit adapter (model/exit_adapter.py, added to the
policy here, identity at first) is trained: the shared weights stay as Stage 3 left them, so the full
depth's actions cannot move (the check then measures a drift of 0) and the held-out frames only report
how far each depth still lags.
"""

from __future__ import annotations

import numpy as np
import torch

from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.training.config import CalibrateConfig
from avavla.training.run import StageRun, clip_and_step

FROZEN = ("encoder.", "exit_gate.", "critic.")  # parameter prefixes the distillation leaves alone
CHECK_EVERY = 3  # one in CHECK_EVERY episodes of the gate's frames is held out of the distillation


def depth_actions(policy: AVAPolicy, batch: dict, grad: bool, adapter_only: bool = False) -> torch.Tensor:
    """(B, K, n_action_steps, A): the executed actions each depth's latent decodes to (mean u). With
    adapter_only, grad reaches the exit adapter alone (the unroll runs without it)."""
    obs = check_observation(batch, policy.config, batched=True)
    model, n_exec = policy.model, policy.config.n_action_steps
    with policy._autocast():
        with torch.no_grad():
            tokens = policy.encode_obs(obs, carried=False)
        with torch.set_grad_enabled(grad and not adapter_only):
            ctx = model.context(tokens)
            _, steps = model.unroll(ctx, policy.max_steps, u_mode="mean")
        with torch.set_grad_enabled(grad):
            actions = [model.act(s.z, ctx, k + 1).mean[:, :n_exec] for k, s in enumerate(steps)]
            return torch.stack(actions, dim=1).float()


def trained_parameters(policy: AVAPolicy, adapter_only: bool = False) -> list[torch.nn.Parameter]:
    """What the distillation tunes: the exit adapter alone, or every parameter outside FROZEN."""
    if adapter_only:
        return list(policy.model.exit_adapter.parameters())
    return [
        p
        for name, p in policy.model.named_parameters()
        if not name.startswith(FROZEN + ("exit_adapter.",)) and p.requires_grad
    ]


def split_check_frames(batches: list[dict], every: int = CHECK_EVERY) -> tuple[list[dict], list[dict]]:
    """(distilled, check): within each task, every `every`-th of its episodes (ranked by episode index,
    so no task is all held out or all kept) is held out to watch the full depth drift; where that leaves
    either side empty (no task has `every` episodes), every `every`-th episode overall; without episode
    indices, or with a single episode, every `every`-th batch."""
    if all("episode_index" in b for b in batches):
        for key in (_tasks, lambda b: [""] * len(_episodes(b))):  # per task, then over all episodes
            distilled, check = _split_episodes(batches, key, every)
            if distilled and check:
                return distilled, check
    return (
        [b for i, b in enumerate(batches) if i % every != every - 1],
        [b for i, b in enumerate(batches) if i % every == every - 1],
    )


def _split_episodes(batches: list[dict], key, every: int) -> tuple[list[dict], list[dict]]:
    """Hold out the rows of every `every`-th episode (by index) of each group `key` puts rows in."""
    episodes: dict[str, set[int]] = {}
    for batch in batches:
        for group, episode in zip(key(batch), _episodes(batch).tolist()):
            episodes.setdefault(group, set()).add(episode)
    held_out = {(g, e) for g, eps in episodes.items() for r, e in enumerate(sorted(eps)) if r % every == every - 1}
    distilled: list[dict] = []
    check: list[dict] = []
    for batch in batches:
        held = torch.tensor([pair in held_out for pair in zip(key(batch), _episodes(batch).tolist())])
        for rows, out in ((~held, distilled), (held, check)):
            if rows.any():
                out.append(_rows(batch, rows))
    return distilled, check


def _episodes(batch: dict) -> torch.Tensor:
    return torch.as_tensor(batch["episode_index"]).reshape(-1)


def _tasks(batch: dict) -> list[str]:
    """Each row's task: its task_index where the batch carries one (datasets), else its instruction."""
    if "task_index" in batch:
        return [f"#{int(t)}" for t in torch.as_tensor(batch["task_index"]).reshape(-1)]
    task = batch.get("task")
    return [str(t) for t in task] if isinstance(task, list | tuple) else [""] * len(_episodes(batch))


def _rows(batch: dict, rows: torch.Tensor) -> dict:
    picked = rows.nonzero().flatten().tolist()
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor | np.ndarray):
            out[k] = v[rows.numpy()] if isinstance(v, np.ndarray) else v[rows]
        elif isinstance(v, list | tuple):
            out[k] = [v[i] for i in picked]
        else:
            raise TypeError(f"cannot split batch field {k!r} of type {type(v).__name__} by rows")
    return out


def _check(policy: AVAPolicy, batches: list[dict], start: list[torch.Tensor], epsilon: float) -> dict:
    """On held-out frames: the share whose full-depth executed actions moved by more than epsilon from
    the starting policy's ("drift"), and the share of each depth's that lie further than epsilon from
    the current full depth's (the exits the gate would have to refuse). By the triangle inequality and a
    union bound, an exit within epsilon of the current full depth (the gate's certificate: probability
    >= 1 - delta, at confidence 1 - risk_confidence) is within 2 epsilon of the starting policy's action
    except with probability <= delta + p_drift. The drift share estimates p_drift on the held-out
    episodes (a point estimate over correlated frames of the same state distribution, not a bound)."""
    moved, lag = [], []
    for batch, target in zip(batches, start):
        actions = depth_actions(policy, batch, grad=False)
        moved.append((actions[:, -1] - target).abs().amax((-1, -2)))
        lag.append((actions - actions[:, -1:]).abs().amax((-1, -2)) > epsilon)
    shift = torch.cat(moved)
    return {
        "drift": (shift > epsilon).float().mean().item(),
        "mean_shift": shift.mean().item(),  # mean inf-norm move of the full depth's executed actions
        "lag": torch.cat(lag).float().mean(0).tolist(),
    }


def distill_depths(
    policy: AVAPolicy, batches: list[dict], cfg: CalibrateConfig, run: StageRun | None = None, seed: int = 0
) -> dict:
    """Up to cfg.distill_steps Adam steps of mean_k ||a_k - a_K^start||^2 over the executed actions, one of
    the distilled batches at a time drawn at random; the targets a_K^start are computed first, without
    grad. Every cfg.distill_check_every steps the held-out check frames (split_check_frames) are scored;
    once their drift exceeds cfg.distill_max_drift the weights of the last check within it are put back
    and the distillation stops. Returns the losses, the checks, where it stopped and why, and the mean
    deviation of each depth from the targets after, on the distilled frames."""
    if not batches:
        raise ValueError("calibrate.distill_steps > 0 needs frames to distil on; the loader yielded none")
    batches, check = split_check_frames(batches)
    if not check and cfg.distill_max_drift < 1.0:
        raise ValueError(
            f"calibrate.distill_max_drift={cfg.distill_max_drift:g} needs frames held out to check the drift on, "
            f"but the gate's {len(batches)} batch(es) leave none: use more frames (calibrate.max_batches, "
            "calibrate.rollout_episodes) or calibrate.distill_max_drift=1 to distil without the check"
        )
    was_training = policy.training
    policy.eval()  # no dropout: the latents inference will see
    targets = [depth_actions(policy, b, grad=False)[:, -1] for b in batches]
    check_start = [depth_actions(policy, b, grad=False)[:, -1] for b in check]
    adapter_only = bool(cfg.distill_adapter)
    if adapter_only:  # identity at first and at full depth: the targets above stay the model's
        policy.add_exit_adapter(cfg.distill_adapter, seed)
    params = trained_parameters(policy, adapter_only)
    optimizer = torch.optim.Adam(params, lr=cfg.distill_lr)
    generator = torch.Generator().manual_seed(seed)
    bar = run.progress(cfg.distill_steps) if run is not None else None
    checks = [{"step": 0, **_check(policy, check, check_start, cfg.risk_epsilon)}] if check else []
    kept, kept_step = [p.detach().clone() for p in params], 0
    stop = "distill_steps reached" if check else "distill_steps reached (no held-out episode to check the drift on)"
    first = last = float("nan")
    try:
        for step in range(1, cfg.distill_steps + 1):
            i = int(torch.randint(len(batches), (1,), generator=generator))
            actions = depth_actions(policy, batches[i], grad=True, adapter_only=adapter_only)
            loss = (actions - targets[i][:, None]).pow(2).mean()
            loss.backward()
            grad_norm = clip_and_step(optimizer, params, max_norm=1.0)
            first = loss.item() if step == 1 else first
            last = loss.item()
            if bar is not None:
                bar.update(1)
            checked = bool(check) and (step % cfg.distill_check_every == 0 or step == cfg.distill_steps)
            logs = {"distill/loss": last, "distill/grad_norm": grad_norm}
            if checked:  # depth_actions unrolls the model itself: no inference cache to refresh
                checks.append({"step": step, "loss": last, **_check(policy, check, check_start, cfg.risk_epsilon)})
                logs |= {"distill/drift": checks[-1]["drift"], "distill/lag_depth1": checks[-1]["lag"][0]}
            if run is not None and (checked or step % cfg.log_every == 0 or step == cfg.distill_steps):
                run.log(step, logs)
            if checked and checks[-1]["drift"] > cfg.distill_max_drift:
                stop = (
                    f"drift {checks[-1]['drift']:.3f} > distill_max_drift {cfg.distill_max_drift:g} at step {step}; "
                    f"kept step {kept_step}"
                )
                with torch.no_grad():  # back to the last check within budget
                    for p, saved in zip(params, kept):
                        p.copy_(saved)
                break
            if checked:
                kept, kept_step = [p.detach().clone() for p in params], step
        if not check:
            kept_step = cfg.distill_steps
    finally:
        if bar is not None:
            bar.close()
        policy.model.zero_grad(set_to_none=True)  # no gradient outlives the distillation (the head's included)
        policy.model.invalidate_inference_cache()
        policy.train(was_training)
    after = torch.cat(
        [(depth_actions(policy, b, grad=False) - t[:, None]).abs().amax((-1, -2)) for b, t in zip(batches, targets)]
    )  # (N, K) inf-norm deviation of each depth's executed actions from the starting full depth's
    return {
        "steps": kept_step,
        "max_steps": cfg.distill_steps,
        "stopped": stop,
        "max_drift": cfg.distill_max_drift,
        "adapter": cfg.distill_adapter,
        "n_frames": sum(len(t) for t in targets),
        "n_check_frames": sum(len(t) for t in check_start),
        "checks": checks,
        "first_loss": first,
        "last_loss": last,
        "deviation": after.mean(0).tolist(),
    }
