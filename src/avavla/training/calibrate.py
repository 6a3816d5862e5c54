"""Stage 4: exit-gate calibration (paper appendix "Stage 4: Exit Gate Calibration").

The frames are held-out demonstration episodes (calibrate.frames "demos") or the policy's own
closed-loop states (frames "rollouts", training/calibration_frames.py). With calibrate.distill_steps
the early depths are first distilled onto the full depth on the gate's frames, stopping once the full
depth drifts on held-out episodes of them (calibrate.distill_max_drift; training/depth_distill.py).

1. Trace: unroll K = max_steps reasoning iterations with mean u (as inference does) and score the
   decision quality of every latent z_1..z_K: minus the action error against the demonstration,
   or the critic's value V(z_k).
2. Label: z_k is positive (safe to exit) when the actions it would execute lie within
   risk_epsilon of the full-depth ones (label_rule "deviation", the event step 4 certifies), or,
   with the paper's rule ("lookahead"), when `lookahead` more iterations improve quality by less
   than `delta` (k = 3, delta = 0.05).
3. Train g_omega alone with class-balanced BCE on (z_k, label_k); everything else stays as is.
4. Sweep tau (a grid plus quantiles of the held-out scores) on held-out batches (mean exit
   iterations, action error at exit, risk that the executed actions deviate from full depth's),
   and choose tau by Learn-then-Test risk control (training/risk.py) on held-out frames thinned
   to one per `risk_stride` steps of an episode.

The stage takes minutes, so it is not resumable mid-way: an unfinished run starts again from
scratch, and a finished one (status done) is loaded instead of recomputed. Under torchrun every
rank computes the same stage on its own batches and rank 0's result is saved.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import islice

import numpy as np
import torch
import torch.nn.functional as F

from avavla.model.exit_gate import ExitGate, exit_now
from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.training.config import CalibrateConfig
from avavla.training.risk import binomial_upper_bound, select_tau
from avavla.training.run import StageRun, clip_and_step
from avavla.utils.io import atomic_write_text
from avavla.utils.names import lookup

CALIBRATION_JSON = "calibration.json"
NEVER_EXIT_TAU = 1.01  # g_omega is a sigmoid, so score > 1.01 never holds: always run max_steps
QUALITIES = ("action_error", "value")
FRAME_SOURCES = {"demos": "demonstration", "rollouts": "closed-loop rollout"}  # calibrate.frames -> its words


# ---------------------------------------------------------------------------- labels
def lookahead_labels(quality: torch.Tensor, lookahead: int = 3, delta: float = 0.05) -> torch.Tensor:
    """(B, K) quality at depths 1..K -> (B, K) bool: q[min(k + L, K)] - q[k] < delta.

    The last depths look ahead only to K (nothing is left to gain there, so they are positive).
    """
    if lookahead < 1:
        raise ValueError(f"lookahead={lookahead} must be >= 1")
    K = quality.shape[1]
    ahead = torch.clamp(torch.arange(K, device=quality.device) + lookahead, max=K - 1)  # (K,)
    return (quality[:, ahead] - quality) < delta


def deviation_labels(actions: torch.Tensor, n_exec: int, epsilon: float) -> torch.Tensor:
    """(B, K, H, A) chunks decoded at depths 1..K -> (B, K) bool: the first n_exec actions of depth k
    lie within epsilon (inf-norm) of depth K's. The label is the risk event's complement."""
    return executed_deviation(actions, actions[:, -1:], n_exec) <= epsilon


def executed_deviation(actions: torch.Tensor, reference: torch.Tensor, n_exec: int) -> torch.Tensor:
    """max |a - a_ref| over the first n_exec actions of each chunk: (..., H, A) -> (...)."""
    return (actions[..., :n_exec, :] - reference[..., :n_exec, :]).abs().flatten(-2).amax(-1)


def action_error(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """Masked L1 (B, ..., H, A) vs (B, H, A) -> (B, ...), normalised units, over non-padded steps."""
    keep = (~is_pad).to(pred.dtype)  # (B, H)
    keep = keep.view(keep.shape[0], *([1] * (pred.ndim - 3)), keep.shape[1])
    per_step = (pred - target.view(target.shape[0], *([1] * (pred.ndim - 3)), *target.shape[1:])).abs().mean(-1)
    return (per_step * keep).sum(-1) / keep.sum(-1).clamp_min(1.0)


# ---------------------------------------------------------------------------- traces
@dataclass
class DepthTrace:
    """Every latent of a fixed-depth unroll and what each would decide (N samples, K depths)."""

    z: torch.Tensor  # (N, K, Dz) z_1..z_K
    actions: torch.Tensor  # (N, K, H, A) normalised action chunk decoded from each z_k
    target: torch.Tensor  # (N, H, A) normalised demonstration chunk
    is_pad: torch.Tensor  # (N, H) bool
    quality: torch.Tensor  # (N, K) higher is better
    labels: torch.Tensor  # (N, K) bool, safe to exit at z_k
    frame_index: torch.Tensor  # (N,) position in its episode (-1 unknown), for thinning the risk test

    @property
    def error(self) -> torch.Tensor:
        return action_error(self.actions, self.target, self.is_pad)  # (N, K)

    def select(self, rows: torch.Tensor) -> DepthTrace:
        return DepthTrace(*(getattr(self, f)[rows] for f in DepthTrace.__dataclass_fields__))

    @staticmethod
    def cat(traces: list[DepthTrace]) -> DepthTrace:
        if not traces:
            raise ValueError("no batches to calibrate on: the loader yielded nothing")
        return DepthTrace(*(torch.cat([getattr(t, f) for t in traces]) for f in DepthTrace.__dataclass_fields__))


@torch.no_grad()
def trace_batch(policy: AVAPolicy, batch: dict, cfg: CalibrateConfig) -> DepthTrace:
    """Unroll policy.max_steps iterations with mean u (the inference update) and label each z_k."""
    lookup("calibration quality", cfg.quality, dict.fromkeys(QUALITIES))
    obs = check_observation(batch, policy.config, batched=True)
    model = policy.model
    with policy._autocast():
        ctx = policy.encode(obs, carried=False)
        _, steps = model.unroll(ctx, policy.max_steps, u_mode="mean")
        z = torch.stack([s.z for s in steps], dim=1)  # (B, K, Dz)
        # (B, K, H, A): what an exit after k + 1 iterations executes (through the exit adapter, if any)
        actions = torch.stack([model.act(s.z, ctx, k + 1).mean for k, s in enumerate(steps)], dim=1).float()
        values = torch.stack([model.critic(s.z, ctx.obs.pooled) for s in steps], dim=1).float()  # (B, K)
    # a rollout frame (training/calibration_frames.py) has no demonstration: its target is full depth's chunk
    target = policy._action_target(batch) if "action" in batch else actions[:, -1]  # (B, H, A)
    is_pad = torch.as_tensor(batch.get("action_is_pad", torch.zeros(target.shape[:2], dtype=torch.bool)))
    is_pad = is_pad.to(policy.device)
    quality = -action_error(actions, target, is_pad) if cfg.quality == "action_error" else values
    if cfg.label_rule == "deviation":
        labels = deviation_labels(actions, policy.config.n_action_steps, cfg.risk_epsilon)
    else:
        labels = lookahead_labels(quality, cfg.lookahead, cfg.delta)
    frames = torch.as_tensor(batch.get("frame_index", torch.full((len(z),), -1))).flatten().long()
    return DepthTrace(z.float(), actions, target, is_pad, quality, labels, frames.to(z.device))


def collect(policy: AVAPolicy, batches: Iterable[dict], cfg: CalibrateConfig) -> DepthTrace:
    """Traces of the first cfg.max_batches batches, concatenated (CPU-sized: N * K latents).

    A frame seen before (an endless loader wrapped around; batches carry the dataset `index`) is
    dropped: the binomial test of risk.py must count each held-out frame once.
    """
    was_training = policy.training
    policy.eval()  # no dropout: the latents are the ones inference will see
    seen: set[int] = set()
    traces = []
    try:
        for batch in islice(batches, cfg.max_batches):
            trace = trace_batch(policy, batch, cfg)
            if "index" in batch:
                trace = trace.select(_fresh_rows(batch["index"], seen))
            traces.append(trace)
    finally:
        policy.train(was_training)
    return DepthTrace.cat(traces)


def _fresh_rows(index, seen: set[int]) -> torch.Tensor:
    """Rows of this batch whose frame index is not in `seen` (which gains them)."""
    rows = []
    for row, frame in enumerate(torch.as_tensor(index).flatten().tolist()):
        if frame not in seen:
            seen.add(frame)
            rows.append(row)
    return torch.tensor(rows, dtype=torch.long)


# ---------------------------------------------------------------------------- gate training
def balanced_pos_weight(labels: torch.Tensor) -> torch.Tensor:
    """n_neg / n_pos, so both classes weigh the same in the BCE (labels are often mostly positive)."""
    n_pos = labels.sum()
    n_neg = labels.numel() - n_pos
    if n_pos == 0 or n_neg == 0:  # one class only: weighting changes nothing useful
        return torch.tensor(1.0)
    return (n_neg / n_pos).float()


def gate_loss(
    gate: ExitGate, z: torch.Tensor, labels: torch.Tensor, pos_weight: torch.Tensor
) -> tuple[torch.Tensor, dict]:
    """Class-balanced BCE on flattened (rows, Dz) latents; logs loss and accuracy at 0.5."""
    logits = gate.logits(z)
    target = labels.to(logits.dtype)
    loss = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight.to(logits))
    accuracy = ((logits > 0) == labels).float().mean()
    return loss, {"bce": loss.item(), "accuracy": accuracy.item()}


def train_gate(
    gate: ExitGate,
    z: torch.Tensor,
    labels: torch.Tensor,
    cfg: CalibrateConfig,
    run: StageRun | None = None,
    seed: int = 0,
) -> dict:
    """cfg.steps Adam steps on g_omega only; a step takes cfg.batch_size samples with all K depths.

    z (N, K, Dz) is detached, so no gradient reaches the frozen rest of the model.
    """
    param = next(gate.parameters())
    z = z.detach().to(param)
    labels = labels.to(param.device)
    pos_weight = balanced_pos_weight(labels)
    optimizer = torch.optim.Adam(gate.parameters(), lr=cfg.lr)
    generator = torch.Generator().manual_seed(seed)
    gate.train()
    logs: dict = {}
    bar = run.progress(cfg.steps) if run is not None else None
    for step in range(1, cfg.steps + 1):
        idx = torch.randint(0, z.shape[0], (min(cfg.batch_size, z.shape[0]),), generator=generator)
        loss, logs = gate_loss(gate, z[idx].flatten(0, 1), labels[idx].flatten(), pos_weight)
        loss.backward()
        logs["grad_norm"] = clip_and_step(optimizer, gate.parameters(), max_norm=1.0)
        if bar is not None:
            bar.update(1)
        if run is not None and (step % cfg.log_every == 0 or step == cfg.steps):
            run.log(step, {**logs, "pos_weight": float(pos_weight)})
    if bar is not None:
        bar.close()
    gate.eval()
    return {**logs, "pos_weight": float(pos_weight)}


@torch.no_grad()
def gate_scores(gate: ExitGate, z: torch.Tensor) -> torch.Tensor:
    """(N, K, Dz) -> (N, K) g_omega(z_k)."""
    param = next(gate.parameters())
    return gate(z.to(param).flatten(0, 1)).float().view(z.shape[:2])


# ---------------------------------------------------------------------------- sweep
def exit_depths(scores: torch.Tensor, tau: float, min_steps: int) -> torch.Tensor:
    """(N, K) gate scores -> (N,) iterations run under the inference rule (model/exit_gate.exit_now)."""
    N, K = scores.shape
    depth = torch.full((N,), K, dtype=torch.long, device=scores.device)
    done = torch.zeros(N, dtype=torch.bool, device=scores.device)
    for k in range(K):
        now = exit_now(scores[:, k], k, tau, min_steps, K) & ~done
        depth[now], done = k + 1, done | now
    return depth


def deviation(trace: DepthTrace, depth: torch.Tensor, n_exec: int) -> torch.Tensor:
    """(N,) ||a_exit - a_full||_inf over the n_exec actions that are executed (normalised units).

    Both chunks are model outputs, so demo padding does not matter; the rest of the chunk is
    never executed (issue 9: counting it made the risk test refuse safe exits).
    """
    a_exit = trace.actions[torch.arange(len(depth)), depth - 1]  # (N, H, A)
    return executed_deviation(a_exit, trace.actions[:, -1], n_exec)


def candidate_taus(grid: Iterable[float], scores: torch.Tensor, n_quantiles: int) -> list[float]:
    """The grid plus n_quantiles quantiles of the scores (below 1, where exits happen), sorted, unique."""
    taus = {float(t) for t in grid}
    if n_quantiles and scores.numel():
        q = torch.quantile(scores.flatten().double(), torch.linspace(0, 1, n_quantiles + 2, dtype=torch.float64)[1:-1])
        taus |= {round(float(t), 6) for t in q if float(t) < 1.0}
    return sorted(taus)


def risk_rows(trace: DepthTrace, stride: int) -> torch.Tensor:
    """Rows the risk test counts: frames at least `stride` steps apart in their episode (unknown: all)."""
    keep = (trace.frame_index < 0) | (trace.frame_index % stride == 0)
    return torch.nonzero(keep).flatten()


def sweep(
    trace: DepthTrace,
    scores: torch.Tensor,
    taus: Iterable[float],
    min_steps: int,
    epsilon: float,
    n_exec: int,
    stride: int = 1,
) -> tuple[list[dict], dict[float, np.ndarray]]:
    """Per tau: mean exit iterations, action error at exit, risk P(dev > epsilon); and the error
    arrays of the thinned rows the LTT test counts."""
    return _sweep(trace, "tau", taus, lambda tau: exit_depths(scores, tau, min_steps), epsilon, n_exec, stride)


def _sweep(
    trace: DepthTrace, name: str, thresholds: Iterable[float], depths, epsilon: float, n_exec: int, stride: int
) -> tuple[list[dict], dict[float, np.ndarray]]:
    """One row per threshold t of an exit rule whose exit depths are depths(t) (N,)."""
    rows, errors = [], {}
    error = trace.error  # (N, K)
    tested = risk_rows(trace, stride)
    for t in thresholds:
        depth = depths(t)
        exceeded = deviation(trace, depth, n_exec) > epsilon
        errors[float(t)] = exceeded[tested].cpu().numpy()
        rows.append(
            {
                name: float(t),
                "mean_steps": depth.float().mean().item(),
                "action_error": error[torch.arange(len(depth)), depth - 1].mean().item(),
                "risk": exceeded.float().mean().item(),
            }
        )
    return rows, errors


def agreement_depths(trace: DepthTrace, eta: float, min_steps: int, n_exec: int) -> torch.Tensor:
    """(N,) exit depths of DeeR-VLA's rule (Yue et al., 2024): stop after the first iteration k >= min_steps
    whose executed actions moved by at most eta (inf-norm) from iteration k-1's; else at K."""
    N, K = trace.actions.shape[:2]
    moved = executed_deviation(trace.actions[:, 1:], trace.actions[:, :-1], n_exec)  # (N, K-1): depth 2..K
    depth = torch.full((N,), K, dtype=torch.long, device=moved.device)
    done = torch.zeros(N, dtype=torch.bool, device=moved.device)
    for k in range(max(min_steps, 2), K):  # depth k agrees with depth k - 1
        now = (moved[:, k - 2] <= eta) & ~done
        depth[now], done = k, done | now
    return depth


def agreement_sweep(
    trace: DepthTrace, etas: Iterable[float], min_steps: int, epsilon: float, n_exec: int, stride: int
) -> tuple[list[dict], dict[float, np.ndarray]]:
    """The sweep of `sweep` for the agreement rule, threshold eta instead of tau (compared in calibration.json)."""
    return _sweep(
        trace, "eta", etas, lambda eta: agreement_depths(trace, eta, min_steps, n_exec), epsilon, n_exec, stride
    )


def compare_agreement(val: DepthTrace, cfg: CalibrateConfig, min_steps: int, n_exec: int) -> dict:
    """DeeR-VLA's exit rule on the same held-out traces and risk test as the gate: its sweep and the
    loosest eta LTT certifies (tested from the strictest eta up, as taus are from the highest down)."""
    etas = [cfg.risk_epsilon * f for f in (0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0)]
    rows, errors = agreement_sweep(val, etas, min_steps, cfg.risk_epsilon, n_exec, cfg.risk_stride)
    # select_tau tests from the largest key down; a small eta is the conservative end, so key by -eta
    chosen, table = select_tau(
        [-e for e in errors], {-e: v for e, v in errors.items()}, cfg.risk_delta, cfg.risk_confidence
    )
    eta = None if chosen is None else -chosen
    row = next((r for r in rows if eta is not None and abs(r["eta"] - eta) < 1e-12), None)
    return {
        "sweep": rows,
        "eta": eta,
        "mean_steps": None if row is None else row["mean_steps"],
        "ltt": [{"eta": -r["tau"], **{k: v for k, v in r.items() if k != "tau"}} for r in table],
    }


# ---------------------------------------------------------------------------- the stage
def choose_tau(errors: dict[float, np.ndarray], cfg: CalibrateConfig) -> dict:
    """The LTT choice with its bound; NEVER_EXIT_TAU when no tau is certified (always full depth)."""
    tau, table = select_tau(list(errors), errors, cfg.risk_delta, cfg.risk_confidence)
    row = next((r for r in table if r["tau"] == tau), None)
    bound = None if row is None else binomial_upper_bound(row["n_errors"], row["n"], cfg.risk_confidence)
    return {
        "tau": NEVER_EXIT_TAU if tau is None else tau,
        "source": "ltt" if tau is not None else "never_exit (no tau passed the risk test)",
        "ltt": table,
        "bound": {
            "epsilon": cfg.risk_epsilon,
            "delta": cfg.risk_delta,
            "alpha": cfg.risk_confidence,
            "empirical_risk": 0.0 if row is None else row["risk"],
            "p_value": None if row is None else row["p_value"],
            "risk_upper_bound": 0.0 if row is None else bound,
            "statement": f"with probability >= {1 - cfg.risk_confidence:g}, "
            f"P(||a_exit - a_full||_inf > {cfg.risk_epsilon:g} over the executed actions) <= {cfg.risk_delta:g}",
            "samples": f"held-out {FRAME_SOURCES[cfg.frames]} frames {cfg.risk_stride} env steps apart "
            f"(one in {cfg.risk_stride})",
        },
    }


def apply_tau(policy: AVAPolicy, tau: float) -> None:
    """Into the config (saved in config.json, used by from_pretrained) and the live exit rule."""
    policy.config = policy.config.with_overrides({"tau": float(tau)})
    policy.model.cfg = policy.config  # one config object (bench edits policy.config.fused_inference in place)
    policy.set_exit(tau=float(tau))


def calibrate(
    policy: AVAPolicy,
    cfg: CalibrateConfig,
    train_batches: Iterable[dict],
    val_batches: Iterable[dict],
    run: StageRun | None = None,
    seed: int = 0,
) -> dict:
    """Label, train the gate, sweep and choose tau on val_batches (disjoint from train_batches); with
    cfg.distill_steps, distil the depths onto full depth on the train batches first (depth_distill.py)."""
    distilled = None
    if cfg.distill_steps:
        from avavla.training.depth_distill import distill_depths

        train_batches = list(islice(train_batches, cfg.max_batches))  # read twice: distillation, then the trace
        distilled = distill_depths(policy, train_batches, cfg, run, seed)
    train = collect(policy, train_batches, cfg)
    gate_logs = train_gate(policy.model.exit_gate, train.z, train.labels, cfg, run, seed)
    val = collect(policy, val_batches, cfg)
    scores = gate_scores(policy.model.exit_gate, val.z)
    rows, errors = sweep(
        val,
        scores,
        candidate_taus(cfg.taus, scores, cfg.score_quantiles),
        policy.min_steps,
        cfg.risk_epsilon,
        policy.config.n_action_steps,
        cfg.risk_stride,
    )
    choice = choose_tau(errors, cfg)
    apply_tau(policy, choice["tau"])
    agreement = compare_agreement(val, cfg, policy.min_steps, policy.config.n_action_steps)
    return {
        "tau": choice["tau"],
        "tau_source": choice["source"],
        "quality": cfg.quality,
        "positive_rate": {"train": train.labels.float().mean().item(), "val": val.labels.float().mean().item()},
        "gate": gate_logs,
        "n_train": len(train.z),
        "n_val": len(val.z),
        "label_rule": cfg.label_rule,
        "frames": cfg.frames,
        "n_risk_samples": len(risk_rows(val, cfg.risk_stride)),
        "risk_stride": cfg.risk_stride,
        "full_depth": {"mean_steps": float(policy.max_steps), "action_error": val.error[:, -1].mean().item()},
        "sweep": rows,
        "ltt": choice["ltt"],
        "bound": choice["bound"],
        "agreement_rule": agreement,
        "distill": distilled,
    }


def run_calibrate(
    policy: AVAPolicy,
    cfg: CalibrateConfig,
    run: StageRun,
    train_batches: Iterable[dict] | None = None,
    val_batches: Iterable[dict] | None = None,
    tasks: list[str] | None = None,
    async_envs: bool = True,
) -> dict:
    """Stage 4 end to end: calibrate, save the policy with its tau, write run.dir/calibration.json.

    cfg.frames "demos" reads train_batches / val_batches (the held-out demonstration episodes);
    "rollouts" runs the policy in `tasks` first (training/calibration_frames.py) and reads its frames."""
    status = run.status()
    if status is not None and status.get("done"):
        return _load_finished(policy, run, status)
    rollouts = None
    if cfg.frames == "rollouts":
        train_batches, val_batches, rollouts = _rollout_batches(policy, cfg, run, tasks, async_envs)
    elif train_batches is None or val_batches is None:
        raise ValueError("calibrate.frames='demos' needs train_batches and val_batches")
    result = calibrate(policy, cfg, train_batches, val_batches, run, run.seed)
    if rollouts is not None:
        result["rollouts"] = rollouts
    run.log(
        cfg.steps,
        {k: result[k] for k in ("tau", "n_train", "n_val")}
        | {"positive_rate": result["positive_rate"]["train"], **_bound_logs(result["bound"])},
    )
    # run.save swaps run.dir atomically, so the table rides in trainer_state.json and is copied after
    run.save(policy, cfg.steps, done=True, metrics=result)
    _write_calibration(run, result)
    return result


def _rollout_batches(
    policy: AVAPolicy, cfg: CalibrateConfig, run: StageRun, tasks: list[str] | None, async_envs: bool = True
):
    """The gate's and the risk test's batches from closed-loop episodes, and the rollouts' summary."""
    from avavla.training.calibration_frames import rollout_frames, split_by_episode

    if not tasks:
        raise ValueError("calibrate.frames='rollouts' needs the suite's tasks to roll the policy out in")
    frames, summary = rollout_frames(
        policy,
        tasks,
        cfg.rollout_episodes,
        run.rank_seed,
        cfg.rollout_n_envs,
        cfg.rollout_max_steps,
        progress=run.is_main and run.show_progress,
        async_=async_envs,
    )
    train, val = split_by_episode(frames)
    summary |= {"n_train_frames": len(train), "n_val_frames": len(val)}
    run.log(0, {f"rollouts/{k}": v for k, v in summary.items()})
    return train.batches(cfg.batch_size), val.batches(cfg.batch_size), summary


def _bound_logs(bound: dict) -> dict:
    return {f"risk/{k}": v for k, v in bound.items() if isinstance(v, (int, float))}


def _write_calibration(run: StageRun, result: dict) -> None:
    if run.is_main:
        atomic_write_text(run.dir / CALIBRATION_JSON, json.dumps(result, indent=2) + "\n")


def _load_finished(policy: AVAPolicy, run: StageRun, status: dict) -> dict:
    """A finished stage: load its gate and tau into `policy`; rewrite calibration.json if a kill lost it."""
    saved = run.load_policy()
    if saved.config.exit_adapter_hidden:  # Stage 4 distilled into an exit adapter (calibrate.distill_adapter)
        policy.add_exit_adapter(saved.config.exit_adapter_hidden)
    policy.load_state_dict(saved.state_dict())
    apply_tau(policy, saved.config.tau)
    result = status["metrics"]
    if not (run.dir / CALIBRATION_JSON).exists():
        _write_calibration(run, result)
    return result
