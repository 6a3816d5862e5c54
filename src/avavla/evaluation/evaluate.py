"""Success-rate evaluation of a policy on a Meta-World or LIBERO suite, over vector envs in lockstep.

Protocol (docs/architecture.md, section 3): N episodes per task, up to 500 steps, success = the env's
`success` flag at any step; results per task, per difficulty group and overall, where
`pc_success_group_mean` is the unweighted mean over groups that published tables report.
Episode seeds come from `avavla.envs.seeding.eval_episode_seed`, disjoint from collection seeds.
The result (and OUT/eval_info.json) follows lerobot-eval's schema (`avavla.evaluation.schema`), with
what AVA-VLA adds (reasoning iterations per step, exit scores, latency) in its own `ava` block.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from avavla.envs import eval_episode_seed, resolve_suite
from avavla.envs.instructions import heldout_wordings
from avavla.envs.metaworld_env import IMAGE_PREFIX, EnvConfig, make_env
from avavla.envs.vector import make_vector_env
from avavla.evaluation.policies import PolicyRunner
from avavla.evaluation.schema import summarise, task_entry, task_ref
from avavla.utils.io import atomic_write_text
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


def make_libero_eval_env(cfg) -> gym.Env:
    """make_eval_env for a LiberoEnvConfig."""
    from avavla.envs.libero.env import make_libero_env

    return EpisodeLatch(make_libero_env(cfg))


@dataclasses.dataclass
class BatchResult:
    """Outcome of one lockstep batch of episodes (one entry per active env)."""

    successes: list[bool]
    lengths: list[int]  # steps until success or the end of the episode
    frames: dict[int, list[np.ndarray]]  # env index -> (H, W, 3) frames, for the envs recorded
    sum_rewards: list[float]  # the env's shaped reward summed over the episode (lerobot's sum_reward)
    max_rewards: list[float]  # ... and its maximum


def _obs_batch(obs: dict, info: dict, runner: PolicyRunner, instructions: list[str] | None = None) -> dict:
    batch = dict(obs)
    batch["task"] = list(instructions) if instructions else [str(t) for t in info["task"]]
    if runner.needs_privileged:
        batch["privileged.full_state"] = np.asarray(info["privileged"]["full_state"])  # (N, 39)
        batch["privileged.task_name"] = [str(t) for t in info["task_name"]]
    return batch


def run_batch(
    venv: gym.vector.VectorEnv,
    runner: PolicyRunner,
    seeds: list[int],
    max_steps: int,
    record: set[int] = frozenset(),
    instructions: list[str] | None = None,
    init_states: list[int] | None = None,
) -> BatchResult:
    """Run len(seeds) <= num_envs episodes in lockstep; spare envs are masked from the start.
    `instructions` (one per seed) replaces what the envs say the task is; `init_states` (one per seed,
    LIBERO) names the official init state each env starts from."""
    n = venv.num_envs
    padded = seeds + [seeds[-1]] * (n - len(seeds))
    if instructions is not None:
        instructions = list(instructions) + [instructions[-1]] * (n - len(instructions))
    if init_states is not None:
        venv.set_attr("init_state", list(init_states) + [init_states[-1]] * (n - len(init_states)))
    obs, info = venv.reset(seed=padded)
    runner.reset()
    done = np.arange(n) >= len(seeds)  # (N,) finished or unused envs: their actions are ignored
    success, lengths = np.zeros(n, bool), np.zeros(n, int)
    sum_r, max_r = np.zeros(n), np.full(n, -np.inf)
    video_key = next((k for k in obs if k.startswith(IMAGE_PREFIX)), None)
    frames: dict[int, list[np.ndarray]] = {i: [] for i in record if video_key}

    def film() -> None:  # the envs' render(): the first camera at EnvConfig.video_size (256 px by default)
        filming = [i for i in frames if not done[i]]
        if filming:  # no render once every recorded episode has ended
            images = venv.call("render")
            for i in filming:
                frames[i].append(images[i])

    film()
    for _ in range(max_steps):
        if done.all():
            break
        actions = np.clip(runner.act(_obs_batch(obs, info, runner, instructions), n, ~done), -1.0, 1.0)  # (N, 4)
        actions[done] = 0.0
        obs, reward, _, _, info = venv.step(actions)
        lengths[~done] += 1
        sum_r[~done] += np.asarray(reward, np.float64)[~done]
        max_r[~done] = np.maximum(max_r, np.asarray(reward, np.float64))[~done]
        success |= np.asarray(info["episode_success"], bool) & ~done
        film()
        done |= np.asarray(info["episode_end"], bool)
    k = len(seeds)
    return BatchResult(success[:k].tolist(), lengths[:k].tolist(), frames, sum_r[:k].tolist(), max_r[:k].tolist())


def _write_video(path: Path, frames: list[np.ndarray], fps: int = 30) -> None:
    """mp4 of (H, W, 3) frames; 30 fps plays the 80 Hz control loop at ~0.4x so motions can be followed."""
    import imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    # macro_block_size=1: 64x64 and other small sizes are written as-is, not rescaled.
    imageio.mimsave(path, frames, fps=fps, macro_block_size=1)


def evaluate(
    policy,
    suite: str = "mt10",
    episodes_per_task: int = 10,
    seed: int = 0,
    n_envs: int = 2,
    max_steps: int | None = None,
    video_dir: str | Path | None = None,
    n_videos: int = 0,
    out_dir: str | Path | None = None,
    env_cfg: EnvConfig | None = None,
    async_: bool = True,
    progress: bool = True,
    torch_threads: int | None = 1,
    wording: str = "canonical",
) -> dict:
    """Evaluate `policy` on every task of `suite`; returns (and writes to out_dir/eval_info.json)
    {"per_task", "per_group", "overall", "config", "ava"} in lerobot-eval's schema (evaluation/schema.py;
    "ava" is None for policies that report no reasoning).

    `suite` is a Meta-World suite or task list, or LIBERO suites / tasks ('libero_spatial', 'libero_goal:3';
    `env_cfg` then a LiberoEnvConfig, episode e of a task starts from its official init state e).
    `env_cfg` is the template for every task (cameras, image size, perturbations); its task and
    max_steps are replaced; None means 500 on Meta-World and each LIBERO suite's own limit.
    Videos of the first `n_videos` episodes (breadth-first over tasks) go to `video_dir`, default
    out_dir/videos. `torch_threads` (default 1) is torch's thread count while evaluating; None leaves
    it alone. wording="heldout" gives episode e of a task the held-out wordings of its task in turn
    (`avavla.envs.wordings`: never seen in training) instead of the canonical one.
    """
    if wording not in WORDING_MODES:
        raise unknown_name_error("wording", wording, WORDING_MODES)
    plan = _plan(suite, env_cfg, episodes_per_task, max_steps, wording)
    tasks, cfg = plan.tasks, plan.cfg
    _check_args(episodes_per_task, n_envs, max_steps or 1, n_videos)
    video_dir = Path(video_dir) if video_dir else (Path(out_dir) / "videos" if out_dir else None)
    if n_videos and video_dir is None:
        raise ValueError(f"n_videos={n_videos} needs video_dir or out_dir to write to")
    runner = PolicyRunner(policy, plan.action_dim)
    start = time.perf_counter()
    venv = make_vector_env(
        cfg,
        min(n_envs, episodes_per_task),
        async_=async_,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        env_fn=plan.env_fn,
    )
    bar = tqdm(total=len(tasks) * episodes_per_task, desc=f"eval {suite}", unit="ep", disable=not progress)
    try:
        per_task, task_steps = [], {}
        with limit_threads(torch_threads):  # avavla.utils.threads: 1 thread beside the env workers
            for t_idx, task in enumerate(tasks):
                venv.call("set_task", task)
                calls = len(runner.trace.steps)
                per_task.append(
                    _eval_task(
                        venv,
                        runner,
                        task,
                        t_idx,
                        len(tasks),
                        episodes_per_task,
                        seed,
                        plan.max_steps(task),
                        n_videos,
                        video_dir,
                        bar,
                        wording,
                        plan.libero,
                    )
                )
                if len(runner.trace.steps) > calls:
                    task_steps[task] = float(np.concatenate(runner.trace.steps[calls:]).mean())
    finally:
        bar.close()
        venv.close()

    per_group, overall = summarise(per_task)
    overall["eval_s"] = time.perf_counter() - start
    overall["eval_ep_s"] = overall["eval_s"] / max(1, overall["n_episodes"])
    config = {
        "suite": suite,
        "tasks": [task_ref(t) for t in tasks],
        "episodes_per_task": episodes_per_task,
        "seed": seed,
        "n_envs": n_envs,
        "max_steps": max_steps if max_steps is not None else {t: plan.max_steps(t) for t in tasks},
        "policy": type(policy).__name__,
        "env": _cfg_json(cfg),
        "wording": wording,
    }
    ava = runner.trace.summary(policy)
    if ava is not None:
        ava["per_task_mean_reasoning_steps"] = task_steps
    info = {"per_task": per_task, "per_group": per_group, "overall": overall, "config": config, "ava": ava}
    if out_dir is not None:
        atomic_write_text(Path(out_dir) / "eval_info.json", json.dumps(info, indent=2) + "\n")
    return info


def _eval_task(
    venv,
    runner,
    task,
    t_idx,
    n_tasks,
    episodes,
    seed,
    max_steps,
    n_videos,
    video_dir,
    bar,
    wording: str = "canonical",
    libero: bool = False,
) -> dict:
    seeds = [eval_episode_seed(seed, e) for e in range(episodes)]
    inits = list(range(episodes)) if libero else None  # LIBERO protocol: episode e from official init state e
    texts = None
    if wording == "heldout":
        held = heldout_wordings(task)
        texts = [held[e % len(held)] for e in range(episodes)]
    successes, lengths, sum_r, max_r, videos = [], [], [], [], []
    for start in range(0, episodes, venv.num_envs):
        batch = seeds[start : start + venv.num_envs]
        # Breadth-first over tasks: episode e of task t is video number e * n_tasks + t.
        record = {i for i in range(len(batch)) if (start + i) * n_tasks + t_idx < n_videos}
        end = start + venv.num_envs
        words, init = (texts[start:end] if texts else None), (inits[start:end] if inits else None)
        res = run_batch(venv, runner, batch, max_steps, record, words, init)
        for i, frames in res.frames.items():
            outcome = "success" if res.successes[i] else "failure"
            videos.append(str(video_dir / f"{task}_ep{start + i:03d}_{outcome}.mp4"))
            _write_video(Path(videos[-1]), frames)
        successes += res.successes
        lengths += res.lengths
        sum_r += res.sum_rewards
        max_r += res.max_rewards
        bar.update(len(batch))
        bar.set_postfix(task=task, pc_success=f"{100 * np.mean(successes):.0f}")
    extra = {"instructions": texts} if texts else {}
    if inits is not None:
        extra["init_states"] = inits
    return task_entry(
        task,
        {
            "sum_rewards": sum_r,
            "max_rewards": max_r,
            "successes": successes,
            "video_paths": videos,
            "seeds": seeds,
            "episode_lengths": lengths,
            **extra,
        },
    )


@dataclasses.dataclass
class _Plan:
    """What differs between the benchmarks evaluate() runs: tasks, env config and builder, limits."""

    tasks: list[str]
    cfg: object  # EnvConfig or LiberoEnvConfig, its task set to the first task
    env_fn: object  # module-level env builder, picklable for spawned workers
    max_steps: object  # task -> episode limit
    action_dim: int
    libero: bool


def _plan(suite: str, env_cfg, episodes_per_task: int, max_steps: int | None, wording: str) -> _Plan:
    from avavla.envs.libero import suites as libero_suites

    if not libero_suites.is_libero_suite(suite):
        if env_cfg is not None and not isinstance(env_cfg, EnvConfig):
            raise ValueError(f"Meta-World suite {suite!r} needs an EnvConfig, not {type(env_cfg).__name__}")
        tasks = resolve_suite(suite)
        steps = 500 if max_steps is None else max_steps
        cfg = dataclasses.replace(env_cfg or EnvConfig(), task=tasks[0], max_steps=steps)
        return _Plan(tasks, cfg, make_eval_env, lambda task: steps, 4, libero=False)
    from avavla.envs.libero.env import LiberoEnvConfig

    if env_cfg is not None and not isinstance(env_cfg, LiberoEnvConfig):
        raise ValueError(f"LIBERO suite {suite!r} needs a LiberoEnvConfig, not {type(env_cfg).__name__}")
    if wording != "canonical":
        raise ValueError(f"wording={wording!r}: each LIBERO task has one instruction (its BDDL file's); use canonical")
    if isinstance(episodes_per_task, int) and episodes_per_task > libero_suites.N_INIT_STATES:
        raise ValueError(
            f"episodes_per_task={episodes_per_task}: LIBERO has {libero_suites.N_INIT_STATES} official init states "
            "per task, one per evaluation episode"
        )
    tasks = libero_suites.resolve_libero_suite(suite)
    cfg = dataclasses.replace(env_cfg or LiberoEnvConfig(), task=tasks[0], max_steps=max_steps, init_state=None)
    return _Plan(tasks, cfg, make_libero_eval_env, cfg.episode_limit, libero_suites.ACTION_DIM, libero=True)


def _check_args(episodes_per_task: int, n_envs: int, max_steps: int, n_videos: int) -> None:
    for name, value, low in (
        ("episodes_per_task", episodes_per_task, 1),
        ("n_envs", n_envs, 1),
        ("max_steps", max_steps, 1),
        ("n_videos", n_videos, 0),
    ):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def _cfg_json(cfg) -> dict:
    out = dataclasses.asdict(cfg)
    from avavla.envs.perturbations import spec_text

    out["perturbations"] = [spec_text(p) for p in cfg.perturbations]
    return out
