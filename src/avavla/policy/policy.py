"""AVAPolicy: the public contract around AVAModel (LeRobot-style wrapper, openpi-style `infer`).

The wrapper owns normalisation, the action queue, the history h_{t-1} carried between control
steps, device placement and checkpoints; the nn.Modules own tensors.

    policy = AVAPolicy.from_pretrained("runs/demo/calibrate")
    out = policy.infer({"observation.images.corner2": img, "observation.state": s, "task": "open the drawer"})
    out["actions"]            # (chunk, action_dim) numpy
    out["reasoning_steps"]    # iterations the exit gate let this sample run
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from avavla.config import AVAConfig, policy_name
from avavla.model.ava import AVAModel, ReasoningContext, ReasoningResult
from avavla.model.early_exit import OnExit
from avavla.model.encoder import EncodedObs
from avavla.policy.inputs import (
    ACTION_MARGIN,
    LATENT_BOUND,
    STATE_BOUND,
    STATE_STD_FLOOR,
    check_observation,
    is_batched,
    out_of_range_error,
)
from avavla.policy.normalize import EPS, Normalizer
from avavla.utils.io import atomic_dir
from avavla.utils.names import lookup

CONFIG_NAME, WEIGHTS_NAME, STATS_NAME = "config.json", "model.safetensors", "stats.json"
PREV_ACTION, PREV_LATENT = "observation.prev_action", "observation.prev_latent"
NON_FINITE = "the model produced non-finite actions or latents (NaN or inf)"
# config.json's `policy` field -> the wrapper that loads it (imported when asked for: cot imports this module)
POLICY_CLASSES = {"ava": "avavla.policy.policy:AVAPolicy", "cot": "avavla.policy.cot:CoTPolicy"}


def policy_class(config: AVAConfig) -> type[AVAPolicy]:
    """The wrapper class a model config builds: AVAPolicy, or CoTPolicy for a CoTConfig."""
    module, name = lookup("policy", policy_name(config), POLICY_CLASSES).split(":")
    return getattr(importlib.import_module(module), name)


def non_finite_rows(actions: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """(B,) True where a sample's action chunk (B, H, A) or latent (B, Dz) holds NaN or inf."""
    return ~(torch.isfinite(actions).flatten(1).all(1) & torch.isfinite(z).flatten(1).all(1))


class AVAPolicy(nn.Module):
    name = "ava"  # = policy_name(config) of the configs this class builds
    config_class, model_class = AVAConfig, AVAModel
    reasoning_unit = "iterations"  # what `reasoning_steps` counts (usage_summary's key)

    def __init__(self, config: AVAConfig | None = None, stats: dict | None = None):
        super().__init__()
        self.config = config or self.config_class()
        if policy_name(self.config) != self.name:
            raise ValueError(
                f"a {policy_name(self.config)!r} config builds {policy_class(self.config).__name__}, "
                f"not {type(self).__name__}"
            )
        self.model = self.model_class(self.config)
        self.normalizer = Normalizer(self.config, stats)
        self.to(device=self.config.device, dtype=getattr(torch, self.config.dtype))
        self.normalizer.float()  # stats stay float32 whatever the parameter dtype
        self.tau, self.min_steps, self.max_steps = self.config.tau, self.config.min_steps, self.config.max_steps
        self.last_info: dict = {}
        self.reset_usage()
        self.reset()

    @property
    def device(self) -> torch.device:
        return self.normalizer.state_mean.device

    @classmethod
    def for_dataset(cls, config: AVAConfig, stats: dict | None, dataset) -> AVAPolicy:
        """A fresh policy to train on `dataset` (Stage 1); CoTPolicy builds its vocabulary from it."""
        return cls(config, stats)

    # ------------------------------------------------------------------ episode state
    def reset(self) -> None:
        """Call at every episode start: clears the action queue and the carried history."""
        self._queue: deque[torch.Tensor] = deque()
        self._chunks: deque[torch.Tensor] = deque(maxlen=self.config.chunk_size)  # temporal ensembling
        self._history: dict[str, torch.Tensor] = {}

    def set_exit(self, tau: float | None = None, min_steps: int | None = None, max_steps: int | None = None) -> None:
        """Change the exit rule at inference (threshold sweeps, fixed-depth runs)."""
        self.tau = self.tau if tau is None else float(tau)
        self.min_steps = self.min_steps if min_steps is None else int(min_steps)
        self.max_steps = self.max_steps if max_steps is None else int(max_steps)
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(f"need 1 <= min_steps <= max_steps, got {self.min_steps}, {self.max_steps}")

    def add_exit_adapter(self, hidden: int, seed: int = 0) -> None:
        """Give the policy an identity-initialised per-depth exit adapter (model/exit_adapter.py) of this
        hidden width, saved with it (config.json's exit_adapter_hidden); a no-op if it has one of that width."""
        self.model.add_exit_adapter(hidden, torch.Generator().manual_seed(seed))
        self.config = self.config.with_overrides({"exit_adapter_hidden": self.model.cfg.exit_adapter_hidden})
        self.model.cfg = self.config  # one config object, as set_exit_rule keeps it

    def set_exit_rule(self, rule: str, agreement_eta: float | None = None) -> None:
        """Switch the exit rule at inference: "gate" (g_omega(z) > tau) or "agreement" (DeeR-VLA: exit once
        successive iterations' executed actions moved by at most agreement_eta, normalised units)."""
        eta = {} if agreement_eta is None else {"agreement_eta": float(agreement_eta)}
        self.config = self.config.with_overrides({"exit_rule": rule, **eta})  # validated there
        self.model.cfg = self.config  # the loop reads the rule from the model's config

    def _autocast(self):
        if self.device.type == "cuda" and self.config.autocast_bf16:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------------ encoding
    def _history_vector(self, obs: dict, B: int, carried: bool) -> torch.Tensor | None:
        """[normalised a_{t-1}; z_{t-1}] from the batch, else (inference) the carried history."""
        parts = []
        for part, key, dim in (
            ("action", PREV_ACTION, self.config.action_dim),
            ("latent", PREV_LATENT, self.config.latent_dim),
        ):
            if part not in self.config.history:
                continue
            x = obs.get(key)
            if x is None and carried:
                x = self._history.get(key, torch.zeros(B, dim))
                if x.shape[0] != B:
                    raise ValueError(f"batch size changed from {x.shape[0]} to {B} without reset()")
            if x is None:
                raise ValueError(f"missing key {key!r}: history={self.config.history} needs it in training batches")
            x = x.to(self.device)
            self._check_history(key, x)
            parts.append(self.normalizer.action(x) if part == "action" else x)
        return torch.cat(parts, dim=-1) if parts else None

    # ------------------------------------------------------------------ input ranges
    def check_range(self, obs: dict) -> None:
        """Refuse a validated observation (inputs.check_observation) whose state or history lies far outside
        what the normalisation stats allow; encode() checks the same, the batcher calls this on submit."""
        self._check_state(obs["state"])
        for key in (PREV_ACTION, PREV_LATENT):
            if key in obs:
                self._check_history(key, obs[key])

    def _check_state(self, x: torch.Tensor) -> None:
        norm = self.normalizer
        if not norm.has_stats:  # without stats nothing says what is far (a fresh model, a protocol test)
            return
        mean, width = norm.state_mean.to(x.device), STATE_BOUND * (norm.state_std.to(x.device) + STATE_STD_FLOOR)
        bad = ~((x - mean).abs() <= width)  # NaN counts as bad
        if bad.any():
            raise out_of_range_error(
                "observation.state",
                x,
                bad,
                mean - width,
                mean + width,
                f"the stats' mean +- {STATE_BOUND:g} (std + {STATE_STD_FLOOR:g})",
            )

    def _check_history(self, key: str, x: torch.Tensor) -> None:
        if key == PREV_LATENT:
            bad = ~(x.abs() <= LATENT_BOUND)
            if bad.any():
                raise out_of_range_error(
                    key,
                    x,
                    bad,
                    torch.full_like(x[0], -LATENT_BOUND),
                    torch.full_like(x[0], LATENT_BOUND),
                    "latents stay near (-1, 1)",
                )
            return
        norm = self.normalizer
        if not norm.has_stats:
            return
        span = (norm.action_max - norm.action_min).clamp_min(EPS)
        lo = (norm.action_min - ACTION_MARGIN * span).to(x.device)
        hi = (norm.action_max + ACTION_MARGIN * span).to(x.device)
        bad = ~((x >= lo) & (x <= hi)) & (x != 0)  # 0 is "no previous action" (an episode's first step)
        if bad.any():
            raise out_of_range_error(
                key, x, bad, lo, hi, f"the stats' action min/max widened by {ACTION_MARGIN:g} x (max - min), or 0"
            )

    def encode(self, obs: dict, carried: bool) -> ReasoningContext:
        """psi on a validated observation (inputs.check_observation) -> the reasoning context.

        carried=True (inference) fills missing history keys from the previous call; training
        batches must carry them (carried=False).
        """
        return self.model.context(self.encode_obs(obs, carried))

    def encode_obs(self, obs: dict, carried: bool) -> EncodedObs:
        """The encoder's tokens o~ of a validated observation, before the reasoning context projects them."""
        dev = self.device
        images = [img.to(dev, non_blocking=True) for img in obs["images"]]
        raw_state = obs["state"].to(dev)
        self._check_state(raw_state)  # here, not only in infer: a training batch with bad values fails too
        first: nn.Linear = self.model.encoder.state_mlp[0]  # type: ignore[assignment]  # Sequential[i] is a Module
        state = self.normalizer.state(raw_state).to(first.weight.dtype)
        history = self._history_vector(obs, state.shape[0], carried)
        history = None if history is None else history.to(state.dtype)
        return self.model.encoder(images, state, obs["tasks"], history)

    # ------------------------------------------------------------------ training
    def forward(
        self, batch: dict, u_mode: str = "zero", smoothness_weight: float = 0.0, n_steps: int | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Action-chunk loss through the latent path: (loss, logs).

        u_mode="zero" is Stage 1 (BC, the reasoning policy silent); "mean" or "sample" with
        smoothness_weight = lambda2 is Stage 2 (latent warmup). With deep supervision the action
        loss averages over every iteration's latent, so any exit depth gives a trained action.
        """
        obs, target, is_pad = self._supervised_inputs(batch)
        with self._autocast():
            ctx = self.encode(obs, carried=False)
            z0, steps = self.model.unroll(ctx, n_steps or self.config.train_steps, u_mode)
            depths = range(1, len(steps) + 1) if self.config.deep_supervision else [len(steps)]
            per_depth = torch.stack(
                [self.model.action_head.loss(self.model.act(steps[d - 1].z, ctx, d), target, is_pad) for d in depths]
            )  # (K, B): what an exit at each depth executes
            action_loss = per_depth.mean()
            # mean over latent units, not the sum: summed over 128 dims with lambda2 = 0.1 it started at
            # 35x the action loss and raised held-out action error by 53% (issue 9)
            smooth = torch.stack([s.dz.float().pow(2).mean(-1) for s in steps]).mean()
            loss = action_loss + smoothness_weight * smooth
        logs = {
            "loss": loss.item(),
            "action_loss": action_loss.item(),
            "final_depth_loss": per_depth[-1].mean().item(),
            "smoothness": smooth.item(),
        }
        return loss, logs

    def _supervised_inputs(self, batch: dict) -> tuple[dict, torch.Tensor, torch.Tensor]:
        """A training batch's validated observation, normalised action target (B, H, A) and pad mask (B, H)."""
        obs = check_observation(batch, self.config, batched=True)
        target = self._action_target(batch)
        is_pad = batch.get("action_is_pad")
        is_pad = torch.zeros(target.shape[:2], dtype=torch.bool) if is_pad is None else torch.as_tensor(is_pad)
        return obs, target, is_pad.to(self.device)

    def _action_target(self, batch: dict) -> torch.Tensor:
        """Normalised action chunk (B, H, A) from batch['action']."""
        if "action" not in batch:
            raise ValueError(
                f"missing key 'action': expected a float (B, {self.config.chunk_size}, "
                f"{self.config.action_dim}) chunk; got keys {sorted(batch)}"
            )
        a = torch.as_tensor(batch["action"])
        H, A = self.config.chunk_size, self.config.action_dim
        if not a.is_floating_point() or a.ndim != 3 or tuple(a.shape[1:]) != (H, A):
            raise ValueError(f"'action': expected float (B, {H}, {A}); got shape {tuple(a.shape)} dtype {a.dtype}")
        if not torch.isfinite(a).all():
            raise ValueError("'action' contains NaN or inf")
        return self.normalizer.action(a.float().to(self.device))

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def reason(
        self, obs: dict, exit_at: torch.Tensor | None = None, dynamic: bool = True
    ) -> tuple[ReasoningContext, ReasoningResult, dict]:
        """Encode and run the early-exit loop on a validated observation; returns timings (ms) too."""
        return self._timed_reasoning(
            obs,
            lambda ctx, started: self.model.reason(
                ctx, self.tau, self.min_steps, self.max_steps, dynamic=dynamic, exit_at=exit_at, donate=True
            ),
        )  # ctx was encoded for this call

    def _timed_reasoning(self, obs: dict, run) -> tuple:
        """encode(obs), then run(ctx, started) with started the step's time.perf_counter() start: (ctx, result,
        {"encode_ms", "reason_ms"}), each stage synchronised on CUDA so that its time is its own."""
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        with self._autocast():
            ctx = self.encode(obs, carried=True)
            sync()
            t1 = time.perf_counter()
            result = run(ctx, t0)
            sync()
        t2 = time.perf_counter()
        return ctx, result, {"encode_ms": 1e3 * (t1 - t0), "reason_ms": 1e3 * (t2 - t1)}

    @torch.inference_mode()
    def _predict(self, obs: dict, n_executed: int, exit_at: torch.Tensor | None = None) -> torch.Tensor:
        """exit_at forces per-sample exit depths (benchmarks on an uncalibrated gate)."""
        t0 = time.perf_counter()
        ctx, result, timing = self.reason(obs, exit_at=exit_at)
        t1 = time.perf_counter()
        with self._autocast():
            chunk = self.normalizer.unaction(self.model.decode(result.z, ctx).float())  # (B, H, A)
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        timing["head_ms"] = 1e3 * (time.perf_counter() - t1)
        timing["infer_ms"] = 1e3 * (time.perf_counter() - t0)
        bad = non_finite_rows(chunk, result.z.float())
        if bad.any():  # before any state changes: one bad answer must not poison the next call's history
            raise RuntimeError(
                f"{NON_FINITE} for samples {bad.nonzero().flatten().tolist()}; nothing is returned "
                f"and the carried history is unchanged (corrupt weights? from_pretrained checks them)"
            )
        # h_{t-1} for the next control step: the last action the caller executes, and z_final
        self._history = {PREV_ACTION: chunk[:, n_executed - 1].cpu(), PREV_LATENT: result.z.float().cpu()}
        self.last_info = {**self._result_info(result), "timing": timing}
        self.usage["control_steps"] += int(result.steps.numel())
        self.usage["reasoning_iterations"] += int(result.steps.sum())
        self.usage["infer_ms"] += timing["infer_ms"]
        self.usage["calls"] += 1
        return chunk

    def _result_info(self, result: ReasoningResult) -> dict:
        """What last_info keeps of a reasoning result (per sample, on the CPU)."""
        return {"reasoning_steps": result.steps.cpu(), "exit_scores": result.exit_scores.cpu()}

    def _diagnostics(self, info: dict) -> dict:
        """infer()'s per-sample fields beside the actions, from last_info."""
        return {
            "reasoning_steps": info["reasoning_steps"].numpy(),
            "exit_scores": info["exit_scores"].numpy().astype(np.float32),
        }

    def reason_encoded(self, ctx: ReasoningContext, on_exit: OnExit, started: float) -> None:
        """The reasoning stage on an encoded batch (the server's batcher), each sample answered through
        on_exit as it exits; `started` (time.perf_counter()) is when the batch's step began."""
        self.model.reason(ctx, self.tau, self.min_steps, self.max_steps, dynamic=True, on_exit=on_exit, donate=True)

    def usage_summary(self) -> dict:
        """Mean reasoning iterations (CoT: tokens) per control step and mean inference time since reset_usage()."""
        u = self.usage
        return {
            f"mean_reasoning_{self.reasoning_unit}": u["reasoning_iterations"] / max(1, u["control_steps"]),
            "mean_infer_ms": u["infer_ms"] / max(1, u["calls"]),
            "control_steps": u["control_steps"],
        }

    def reset_usage(self) -> None:
        self.usage = {"control_steps": 0, "reasoning_iterations": 0, "infer_ms": 0.0, "calls": 0}

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, chunk_size, action_dim) unnormalised actions for a batched observation."""
        return self._predict(check_observation(batch, self.config, batched=True), self.config.n_action_steps)

    def select_action(self, batch: dict) -> torch.Tensor:
        """(B, action_dim): the next action from the queue, re-planning every n_action_steps; with
        config.temporal_ensemble > 0, re-planning every step and averaging the overlapping chunks."""
        if self.config.temporal_ensemble > 0:
            return self._ensembled_action(batch)
        if not self._queue:
            chunk = self.predict_action_chunk(batch)
            self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queue.popleft()

    def _ensembled_action(self, batch: dict) -> torch.Tensor:
        self._chunks.append(self._predict(check_observation(batch, self.config, batched=True), 1))
        # chunk j (0 = oldest kept) was planned len - 1 - j steps ago: its row for now is that index
        n = len(self._chunks)
        preds = torch.stack([c[:, n - 1 - j] for j, c in enumerate(self._chunks)])  # (n, B, A)
        w = torch.exp(-self.config.temporal_ensemble * torch.arange(n, dtype=preds.dtype))  # (n,) ACT eq.
        action = (preds * (w / w.sum())[:, None, None]).sum(0)  # (B, A)
        if PREV_ACTION in self._history:
            self._history[PREV_ACTION] = action.cpu()  # what is executed, not the newest plan
        return action

    def infer(self, obs: dict) -> dict:
        """Numpy in, numpy out (openpi's BasePolicy.infer); one observation or a batch.

        Returns actions (chunk, A) or (B, chunk, A), reasoning_steps, exit_scores and timing (ms)
        (CoTPolicy: the reasoning text and token counts in place of the exit scores).
        The next call's history assumes the caller executed the first `n_action_steps` actions; a
        client that executes another number passes "observation.prev_action" itself. Inputs far outside
        the stats' range raise ValueError; a non-finite answer raises RuntimeError and changes nothing.
        """
        batched = is_batched(obs, self.config)
        chunk = self._predict(check_observation(obs, self.config, batched=batched), self.config.n_action_steps)
        info = self.last_info
        out = {"actions": chunk.cpu().numpy().astype(np.float32), **self._diagnostics(info)}
        if not batched:
            out = {k: v[0] for k, v in out.items()}
        out["timing"] = dict(info["timing"])
        return out

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, directory: str | Path) -> Path:
        """config.json + model.safetensors (weights and normalisation stats) + stats.json, atomically.

        stats.json has the stats in readable form and, under "model.safetensors", that file's sha256
        and size: from_pretrained refuses weights overwritten or truncated since (issue 10).
        """
        directory = Path(directory)
        with atomic_dir(directory) as tmp:
            self.config.save(tmp / CONFIG_NAME)
            state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "avavla": type(self).__name__})
            stats = {**self.normalizer.to_stats(), WEIGHTS_NAME: _file_digest(tmp / WEIGHTS_NAME)}
            (tmp / STATS_NAME).write_text(json.dumps(stats, indent=2) + "\n")
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path, **overrides) -> AVAPolicy:
        """Load a folder written by save_pretrained; overrides replace config fields (e.g. device="cuda").

        AVAPolicy.from_pretrained loads every policy: config.json's `policy` field picks the class (a
        CoT baseline's folder gives a CoTPolicy); a subclass refuses another policy's folder.

        Refuses, naming the file and field: a config.json that is not valid JSON or has fields of the
        wrong type or absurd size, weights whose sha256 differs from stats.json's, a truncated or
        unreadable model.safetensors, and NaN/inf in any weight or normalisation statistic. Folders
        written before the sha256 was recorded load without that one check.
        """
        directory = Path(directory)
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (directory / name).is_file():
                raise ValueError(
                    f"{directory}: missing {name}; expected a folder written by {cls.__name__}.save_pretrained"
                )
        config = _load_config(directory / CONFIG_NAME).with_overrides(overrides)
        digest = _check_stats_json(directory / STATS_NAME)
        state = _load_weights(directory / WEIGHTS_NAME, digest, directory / STATS_NAME)
        target = policy_class(config)
        if not issubclass(target, cls):
            raise ValueError(
                f"{directory / CONFIG_NAME}: a {policy_name(config)!r} policy ({target.__name__}); "
                f"load it with {target.__name__}.from_pretrained or AVAPolicy.from_pretrained"
            )
        policy = target(config)
        try:
            missing, unexpected = policy.load_state_dict(state, strict=False)
        except RuntimeError as e:  # shape mismatches
            raise ValueError(f"{directory / WEIGHTS_NAME} does not match {directory / CONFIG_NAME}: {e}") from e
        if missing or unexpected:
            raise ValueError(
                f"{directory / WEIGHTS_NAME} does not match the config: missing {missing[:5]}, "
                f"unexpected {unexpected[:5]}"
            )
        policy.to(config.device)
        return policy


def _file_digest(path: Path) -> dict:
    with path.open("rb") as f:
        return {"sha256": hashlib.file_digest(f, "sha256").hexdigest(), "bytes": path.stat().st_size}


def _load_config(path: Path) -> AVAConfig:
    try:
        return AVAConfig.load(path)
    except (ValueError, TypeError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path}: not a valid AVAConfig: {e}") from e


def _check_stats_json(path: Path) -> dict | None:
    """The weights' recorded digest, after checking that every statistic is finite (the stats that
    act are the copies inside model.safetensors, checked too; a NaN here means the run went wrong)."""
    if not path.is_file():
        return None
    try:
        stats = json.loads(path.read_text())
        digest = stats.pop(WEIGHTS_NAME, None)
        fields = {
            f"{key}.{name}": torch.as_tensor(values, dtype=torch.float64)
            for key, st in stats.items()
            for name, values in st.items()
        }
        if digest is not None:
            digest = {"sha256": str(digest["sha256"]), "bytes": int(digest["bytes"])}
    except (ValueError, TypeError, AttributeError, KeyError) as e:
        raise ValueError(
            f"{path}: expected {{feature: {{stat: [numbers]}}, {WEIGHTS_NAME!r}: {{'sha256', 'bytes'}}}} "
            f"as save_pretrained writes it ({e!r})"
        ) from e
    for field, values in fields.items():
        if not torch.isfinite(values).all():
            raise ValueError(f"{path}: field {field!r}: expected finite numbers; got {values.tolist()}")
    return digest


def _load_weights(path: Path, digest: dict | None, digest_file: Path) -> dict[str, torch.Tensor]:
    """model.safetensors, verified against its recorded digest when there is one; every float tensor finite."""
    if digest is not None:
        got = _file_digest(path)
        if got["bytes"] != digest["bytes"]:
            raise ValueError(
                f"{path}: {got['bytes']} bytes, but {digest_file} field {WEIGHTS_NAME!r} records "
                f"{digest['bytes']} (truncated or replaced after save_pretrained)"
            )
        if got["sha256"] != digest["sha256"]:
            raise ValueError(
                f"{path}: sha256 {got['sha256'][:16]}... differs from {digest['sha256'][:16]}... "
                f"in {digest_file} field {WEIGHTS_NAME!r} (the weights were overwritten after "
                f"save_pretrained)"
            )
    try:
        state = load_file(str(path))
    except SafetensorError as e:
        raise ValueError(f"{path}: not a readable safetensors file ({e}); truncated or overwritten?") from e
    for name, t in state.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            what = "normalisation statistic" if name.startswith("normalizer.") else "weight"
            raise ValueError(f"{path}: {what} {name!r} contains NaN or inf")
    return state
