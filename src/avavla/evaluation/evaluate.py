"""Success-rate evaluation of a policy on a Meta-World suite, over vector envs in lockstep.

Protocol (DESIGN.md section 3): N episodes per task, up to 500 steps, success = the env's
`success` flag at any step; results per task, per difficulty group and overall, where
`pc_success_group_mean` is the unweighted mean over groups that published tables report.
Episode seeds come from `avavla.envs.seeding.eval_episode_seed`, disjoint from collection seeds.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from avavla.envs import eval_episode_seed, resolve_suite, task_group
from avavla.envs.instructions import heldout_wordings
from avavla.envs.metaworld_env import IMAGE_PREFIX, EnvConfig, make_env
from avavla.envs.vector import make_vector_env
from avavla.evaluation.policies import PolicyRunner
from avavla.utils.names import unknown_name_error
from avavla.utils.threads import torch_threads as limit_threads

WORDING_MODES = ("canonical", "heldout")


class EpisodeLatch(gym.Wrapper):
    """Hides episode ends from the vector env so finished envs cost nothing in a lockstep batch.

    gymnasium's vector envs either auto-reset a finished env or refuse to step it; we want it
    frozen until the whole batch ends. The end is reported in info["episode_end"] and info
    ["episode_success"], and later steps replay the final transition without simulating.
    """

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._final = None
        return obs, {**info, "episode_end": False, "episode_success": False}

    def step(self, action):
        if self._final is not None:
            return self._final
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = {**info, "episode_end": terminated or truncated, "episode_success": terminated}
        if terminated or truncated:
            self._final = (obs, 0.0, False, False, info)
        return obs, reward, False, False, info


def make_eval_env(cfg: EnvConfig) -> gym.Env:
    """The env each evaluation worker runs (module-level so spawned workers can unpickle it)."""
    return EpisodeLatch(make_env(cfg))


@dataclasses.dataclass
class BatchResult:
    """Outcome of one lockstep batch of episodes (one entry per active env)."""

    successes: list[bool]
    lengths: list[int]  # steps until success or the end of the episode
    frames: dict[int, list[np.ndarray]]  # env index -> (H, W, 3) frames, for the envs recorded


def _obs_batch(obs: dict, info: dict, runner: PolicyRunner, instructions: list[str] | None = None) -> dict:
    batch = dict(obs)
    batch["task"] = list(instructions) if instructions else [str(t) for t in info["task"]]
    if runner.needs_privileged:
        batch["privileged.full_state"] = np.asarray(info["privileged"]["full_state"])  # (N, 39)
        batch["privileged.task_name"] = [str(t) for t in info["task_name"]]
    return batch


def run_batch(venv: gym.vector.VectorEnv, runner: PolicyRunner, seeds: list[int], max_steps: int,
              record: set[int] = frozenset(), instructions: list[str] | None = None) -> BatchResult:
    """Run len(seeds) <= num_envs episodes in lockstep; spare envs are masked from the start.
    `instructions` (one per seed) replaces what the envs say the task is."""
    n = venv.num_envs
    padded = seeds + [seeds[-1]] * (n - len(seeds))
    if instructions is not None:
        instructions = list(instructions) + [instructions[-1]] * (n - len(instructions))
    obs, info = venv.reset(seed=padded)
    runner.reset()
    done = np.arange(n) >= len(seeds)  # (N,) finished or unused envs: their actions are ignored
    success, lengths = np.zeros(n, bool), np.zeros(n, int)
    video_key = next((k for k in obs if k.startswith(IMAGE_PREFIX)), None)
    frames = {i: [obs[video_key][i]] for i in record if video_key}
    for _ in range(max_steps):
        if done.all():
            break
        actions = np.clip(runner.act(_obs_batch(obs, info, runner, instructions), n), -1.0, 1.0)  # (N, 4)
        actions[done] = 0.0
        obs, _, _, _, info = venv.step(actions)
        lengths[~done] += 1
        success |= np.asarray(info["episode_success"], bool) & ~done
        for i in frames:
            if not done[i]:
                frames[i].append(obs[video_key][i])
        done |= np.asarray(info["episode_end"], bool)
    k = len(seeds)
    return BatchResult(success[:k].tolist(), lengths[:k].tolist(), frames)


def _write_video(path: Path, frames: list[np.ndarray], fps: int = 30) -> None:
    """mp4 of (H, W, 3) frames; 30 fps plays the 80 Hz control loop at ~0.4x so motions can be followed."""
    import imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    # macro_block_size=1: 64x64 and other small sizes are written as-is, not rescaled.
    imageio.mimsave(path, frames, fps=fps, macro_block_size=1)


def summarise(per_task: dict[str, dict]) -> tuple[dict, dict]:
    """(per_group, overall) from per-task results; groups in the suite only."""
    per_group: dict[str, dict] = {}
    for task, res in per_task.items():
        group = per_group.setdefault(task_group(task), {"successes": 0, "n_episodes": 0})
        group["successes"] += sum(res["successes"])
        group["n_episodes"] += res["n_episodes"]
    for group in per_group.values():
        group["pc_success"] = 100.0 * group.pop("successes") / group["n_episodes"]
    n = sum(r["n_episodes"] for r in per_task.values())
    overall = {
        "pc_success": 100.0 * sum(sum(r["successes"]) for r in per_task.values()) / n,
        "pc_success_group_mean": float(np.mean([g["pc_success"] for g in per_group.values()])),
        "n_episodes": n,
    }
    return per_group, overall


def evaluate(policy, suite: str = "mt10", episodes_per_task: int = 10, seed: int = 0, n_envs: int = 2,
             max_steps: int = 500, video_dir: str | Path | None = None, n_videos: int = 0,
             out_dir: str | Path | None = None, env_cfg: EnvConfig | None = None, async_: bool = True,
             progress: bool = True, torch_threads: int | None = 1, wording: str = "canonical") -> dict:
    """Evaluate `policy` on every task of `suite`; returns (and writes to out_dir/eval_info.json)
    {"per_task", "per_group", "overall", "config"}.

    `env_cfg` is the template for every task (cameras, image size, perturbations); its task and
    max_steps are replaced. Videos of the first `n_videos` episodes (breadth-first over tasks)
    go to `video_dir`, default out_dir/videos. `torch_threads` (default 1) is torch's thread count
    while evaluating; None leaves it alone. wording="heldout" gives episode e of a task the
    held-out wordings of its task in turn (`avavla.envs.wordings`: never seen in training)
    instead of the canonical one.
    """
    if wording not in WORDING_MODES:
        raise unknown_name_error("wording", wording, WORDING_MODES)
    tasks = resolve_suite(suite)
    _check_args(episodes_per_task, n_envs, max_steps, n_videos)
    cfg = dataclasses.replace(env_cfg or EnvConfig(), task=tasks[0], max_steps=max_steps)
    video_dir = Path(video_dir) if video_dir else (Path(out_dir) / "videos" if out_dir else None)
    if n_videos and video_dir is None:
        raise ValueError(f"n_videos={n_videos} needs video_dir or out_dir to write to")
    runner = PolicyRunner(policy)
    start = time.perf_counter()
    venv = make_vector_env(cfg, min(n_envs, episodes_per_task), async_=async_,
                           autoreset_mode=gym.vector.AutoresetMode.DISABLED, env_fn=make_eval_env)
    bar = tqdm(total=len(tasks) * episodes_per_task, desc=f"eval {suite}", unit="ep", disable=not progress)
    try:
        per_task = {}
        with limit_threads(torch_threads):  # avavla.utils.threads: 1 thread beside the env workers
            for t_idx, task in enumerate(tasks):
                venv.call("set_task", task)
                per_task[task] = _eval_task(venv, runner, task, t_idx, len(tasks), episodes_per_task, seed,
                                            max_steps, n_videos, video_dir, bar, wording)
    finally:
        bar.close()
        venv.close()

    per_group, overall = summarise(per_task)
    overall["eval_s"] = time.perf_counter() - start
    config = {"suite": suite, "episodes_per_task": episodes_per_task, "seed": seed, "n_envs": n_envs,
              "max_steps": max_steps, "policy": type(policy).__name__, "env": _cfg_json(cfg),
              "wording": wording}
    info = {"per_task": per_task, "per_group": per_group, "overall": overall, "config": config}
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "eval_info.json").write_text(json.dumps(info, indent=2))
    return info


def _eval_task(venv, runner, task, t_idx, n_tasks, episodes, seed, max_steps, n_videos, video_dir, bar,
               wording: str = "canonical") -> dict:
    seeds = [eval_episode_seed(seed, e) for e in range(episodes)]
    held = heldout_wordings(task)
    texts = [held[e % len(held)] for e in range(episodes)] if wording == "heldout" else None
    successes, lengths = [], []
    for start in range(0, episodes, venv.num_envs):
        batch = seeds[start : start + venv.num_envs]
        # Breadth-first over tasks: episode e of task t is video number e * n_tasks + t.
        record = {i for i in range(len(batch)) if (start + i) * n_tasks + t_idx < n_videos}
        res = run_batch(venv, runner, batch, max_steps, record,
                        texts[start : start + venv.num_envs] if texts else None)
        for i, frames in res.frames.items():
            outcome = "success" if res.successes[i] else "failure"
            _write_video(video_dir / f"{task}_ep{start + i:03d}_{outcome}.mp4", frames)
        successes += res.successes
        lengths += res.lengths
        bar.update(len(batch))
        bar.set_postfix(task=task, pc_success=f"{100 * np.mean(successes):.0f}")
    extra = {"instructions": texts} if texts else {}
    return {"pc_success": 100.0 * float(np.mean(successes)), "n_episodes": episodes, "successes": successes, **extra,
            "episode_lengths": lengths, "seeds": seeds, "group": task_group(task)}


def _check_args(episodes_per_task: int, n_envs: int, max_steps: int, n_videos: int) -> None:
    for name, value, low in (("episodes_per_task", episodes_per_task, 1), ("n_envs", n_envs, 1),
                             ("max_steps", max_steps, 1), ("n_videos", n_videos, 0)):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def _cfg_json(cfg: EnvConfig) -> dict:
    out = dataclasses.asdict(cfg)
    out["perturbations"] = [str(p) for p in cfg.perturbations]
    return out
