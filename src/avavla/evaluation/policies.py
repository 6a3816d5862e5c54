"""Baseline policies and the adapter that runs any policy in the evaluation loop.

Policy contract (what `evaluate` calls): `reset()` at the start of each batch of episodes,
then per step either `select_action(obs) -> (N, 4)` or `infer(obs) -> {"actions": (N, 4) or
(N, chunk, 4)}`, with `obs` a dict of numpy arrays batched over envs:
  "observation.images.<cam>"  (N, H, W, 3) uint8
  "observation.state"         (N, 4) float32
  "task"                      list[str] of instructions
Policies that set `needs_privileged = True` also get "privileged.full_state" (N, 39) float64
and "privileged.task_name" list[str] (baselines only: a learned policy never sees these).
"""

from __future__ import annotations

import warnings
from collections import deque

import numpy as np

ACTION_DIM = 4


class RandomPolicy:
    """Uniform actions in [-1, 1]^action_dim (4: Meta-World, 7: LIBERO): the floor every learned policy must beat."""

    needs_privileged = False

    def __init__(self, seed: int = 0, action_dim: int = ACTION_DIM):
        self._rng = np.random.default_rng(seed)
        self.action_dim = action_dim

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict) -> np.ndarray:
        n = len(obs["observation.state"])
        return self._rng.uniform(-1.0, 1.0, (n, self.action_dim)).astype(np.float32)  # (N, A)


class ExpertPolicy:
    """Meta-World's scripted experts (`metaworld.policies`), reading the privileged 39-d state."""

    needs_privileged = True

    def __init__(self) -> None:
        self._experts: dict = {}

    def reset(self) -> None:
        pass  # the scripted experts are stateless

    def _expert(self, task: str):
        if task not in self._experts:
            from metaworld.policies import ENV_POLICY_MAP

            self._experts[task] = ENV_POLICY_MAP[task]()
        return self._experts[task]

    def select_action(self, obs: dict) -> np.ndarray:
        states, tasks = obs["privileged.full_state"], obs["privileged.task_name"]
        with warnings.catch_warnings():
            # The experts' gains overshoot on purpose ("Constant(s) may be too high"); we clip.
            warnings.simplefilter("ignore", UserWarning)
            actions = [self._expert(t).get_action(s) for t, s in zip(tasks, states)]
        return np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0)  # (N, 4)


BUILTIN_POLICIES = {"expert": ExpertPolicy, "random": RandomPolicy}


class ReasoningTrace:
    """What an AVA-VLA (or CoT) policy reported at each of its inference calls during an evaluation:
    reasoning iterations (tokens) and the exit score of every active sample, and the call's latency.

    Read from `policy.usage` / `policy.last_info` (AVAPolicy), so it costs nothing per step; policies
    without them (the baselines) leave it empty.
    """

    def __init__(self) -> None:
        self.steps: list[np.ndarray] = []  # per call: (n_active,) iterations each sample ran
        self.exit_scores: list[np.ndarray] = []  # per call: (n_active,) g_omega at the exit iteration
        self.infer_ms: list[float] = []  # per call: the batch's inference time
        self.batch_sizes: list[int] = []
        self._calls = 0

    def record(self, policy, active: np.ndarray | None) -> None:
        usage = getattr(policy, "usage", None)
        if not isinstance(usage, dict) or usage.get("calls", 0) == self._calls:
            return  # no new inference call (an action came from the queue)
        self._calls = usage["calls"]
        info = policy.last_info
        steps = np.asarray(info["reasoning_steps"]).reshape(-1)  # (N,)
        keep = np.ones(len(steps), bool) if active is None or len(active) != len(steps) else np.asarray(active)
        self.steps.append(steps[keep])
        scores = info.get("exit_scores")
        if scores is not None:  # (N, max_steps), nan where not run: the score at each sample's exit
            scores = np.asarray(scores, dtype=np.float64)
            self.exit_scores.append(scores[np.arange(len(steps)), np.clip(steps - 1, 0, scores.shape[1] - 1)][keep])
        self.infer_ms.append(float(info["timing"]["infer_ms"]))
        self.batch_sizes.append(len(steps))

    def summary(self, policy) -> dict | None:
        """The eval_info.json `ava` block, or None for a policy that reports no reasoning."""
        if not self.steps:
            return None
        steps = np.concatenate(self.steps)
        values, counts = np.unique(steps, return_counts=True)
        out = {
            "policy": type(policy).__name__,
            "reasoning_unit": getattr(policy, "reasoning_unit", "iterations"),
            "control_steps": int(len(steps)),
            "mean_reasoning_steps": float(steps.mean()),
            "reasoning_steps_histogram": {str(int(v)): int(c) for v, c in zip(values, counts)},
            "latency_ms": _quantiles(np.asarray(self.infer_ms)) | {"batch_size": int(np.median(self.batch_sizes))},
            "exit_rule": {k: getattr(policy, k) for k in ("tau", "min_steps", "max_steps") if hasattr(policy, k)},
        }
        config = getattr(policy, "config", None)
        if getattr(config, "exit_rule", None) is not None:
            out["exit_rule"]["rule"] = config.exit_rule
            if config.exit_rule == "agreement":  # the gate's tau is unused then
                out["exit_rule"].pop("tau", None)
                out["exit_rule"]["agreement_eta"] = config.agreement_eta
        if self.exit_scores:
            scores = np.concatenate(self.exit_scores)
            out["exit_score"] = _quantiles(scores[np.isfinite(scores)])
        for key in ("truncate_tokens", "truncate_ms"):
            if hasattr(policy, key):
                out["exit_rule"][key] = getattr(policy, key)
        return out


def _quantiles(x: np.ndarray) -> dict:
    if not len(x):
        return {}
    p10, p50, p90 = np.percentile(x, [10, 50, 90])
    return {"mean": float(x.mean()), "p10": float(p10), "p50": float(p50), "p90": float(p90)}


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


class PolicyRunner:
    """Calls a policy through whichever half of the contract it implements.

    Chunks from `infer` are executed open-loop, one action per step, then re-queried: the
    same receding horizon as LeRobot's `select_action` queue, shared by the lockstep batch.
    """

    def __init__(self, policy, action_dim: int = ACTION_DIM):
        if not hasattr(policy, "reset") or not (hasattr(policy, "select_action") or hasattr(policy, "infer")):
            raise ValueError(f"policy {type(policy).__name__} must define reset() and select_action(obs) or infer(obs)")
        self.policy = policy
        self.action_dim = action_dim  # the env's: 4 for Meta-World, 7 for LIBERO
        self.needs_privileged = bool(getattr(policy, "needs_privileged", False))
        self._queue: deque = deque()
        self.trace = ReasoningTrace()

    def reset(self) -> None:
        self.policy.reset()
        self._queue.clear()

    def act(self, obs: dict, n_envs: int, active: np.ndarray | None = None) -> np.ndarray:
        """(N, 4) float32 actions for the batch `obs`; `active` (N,) bool marks the envs whose episode
        is still running, the rows the reasoning trace keeps."""
        actions = self._act(obs, n_envs)
        self.trace.record(self.policy, active)
        return actions

    def _act(self, obs: dict, n_envs: int) -> np.ndarray:
        if hasattr(self.policy, "select_action"):
            actions = _to_numpy(self.policy.select_action(obs))
        else:
            if not self._queue:
                chunk = _to_numpy(self.policy.infer(obs)["actions"])
                chunk = chunk[:, None] if chunk.ndim == 2 else chunk  # (N, chunk, 4)
                self._check(chunk[:, 0], n_envs)
                self._queue.extend(chunk.transpose(1, 0, 2))  # chunk x (N, 4)
            actions = self._queue.popleft()
        return self._check(actions, n_envs)

    def _check(self, actions: np.ndarray, n_envs: int) -> np.ndarray:
        if actions.shape != (n_envs, self.action_dim):
            raise ValueError(
                f"policy {type(self.policy).__name__} returned actions of shape {actions.shape}; "
                f"expected ({n_envs}, {self.action_dim}) (or (N, chunk, {self.action_dim}) from infer)"
            )
        if not np.all(np.isfinite(actions)):
            raise ValueError(f"policy {type(self.policy).__name__} returned non-finite actions: {actions.tolist()}")
        return actions
