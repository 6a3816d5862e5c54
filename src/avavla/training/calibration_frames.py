"""Stage 4 on the states the policy visits: closed-loop frames for the exit gate and its risk test.

Demonstration frames are the expert's states, and a trained policy drifts from them: on
peg-insert, training seed 2's RL policy exits at its certified tau 0.054 deviated from full
depth by more than 0.1 on 3.5% of its own states against 0.35% of held-out demo frames (issue 9).
A certificate computed on demo frames is then a statement about states the robot does not see.

`calibrate.frames="rollouts"` runs the policy at full depth with mean actions (as evaluation
does) on training-seed episodes of the suite (`envs.seeding.calibration_seed`, never an
evaluation layout) and records the observation of every re-planning step. Even episodes train the
gate; odd ones hold out the frames of the risk test, so the two never share an episode. The
policy has no demonstration to be scored against there, so a rollout frame's target is the
full-depth action chunk and "action_error" in the sweep reads as the error against full depth.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator

import numpy as np
import torch
from tqdm import tqdm

from avavla.evaluation.policies import PolicyRunner
from avavla.policy import AVAPolicy
from avavla.training.calibrate import NEVER_EXIT_TAU
from avavla.utils.threads import torch_threads


@dataclasses.dataclass
class Frames:
    """Observations of re-planning steps, one row each, with their episode and step within it."""

    obs: dict[str, np.ndarray]  # image and state keys, (N, ...) each
    task: list[str]  # (N,) the instruction the policy saw
    episode: np.ndarray  # (N,) int: which rollout episode (0, 1, ... in the order they were run)
    frame_index: np.ndarray  # (N,) int: env step of the frame in its episode

    def __len__(self) -> int:
        return len(self.episode)

    def select(self, rows: np.ndarray) -> Frames:
        rows = np.asarray(rows, dtype=np.int64)
        return Frames(
            {k: v[rows] for k, v in self.obs.items()},
            [self.task[i] for i in rows],
            self.episode[rows],
            self.frame_index[rows],
        )

    def batches(self, batch_size: int) -> Iterator[dict]:
        """Consecutive batches in the policy's input format (no "action": the target is full depth), with
        each row's episode and frame index as a dataset's batches carry them."""
        for start in range(0, len(self), batch_size):
            part = self.select(np.arange(start, min(start + batch_size, len(self))))
            batch: dict = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in part.obs.items()}
            batch["task"] = part.task
            batch["episode_index"] = torch.from_numpy(part.episode)
            batch["frame_index"] = torch.from_numpy(part.frame_index)
            yield batch


class FrameRecorder(PolicyRunner):
    """A PolicyRunner that keeps the observation of each running env at every re-planning step.

    Episodes of a lockstep batch start together and the policy's queue refills every
    `every` steps, so the steps t % every == 0 are exactly the ones whose reasoning is executed.
    """

    def __init__(self, policy, every: int, action_dim: int):
        super().__init__(policy, action_dim)
        self.every, self.t, self.episodes = every, 0, np.zeros(0, np.int64)
        self.parts: list[Frames] = []

    def start(self, episodes: np.ndarray) -> None:
        """The next batch's rollout episode ids, one per env (call before run_batch)."""
        self.episodes = np.asarray(episodes, np.int64)

    def reset(self) -> None:
        super().reset()
        self.t = 0

    def act(self, obs: dict, n_envs: int, active: np.ndarray | None = None) -> np.ndarray:
        if self.t % self.every == 0:
            rows = np.flatnonzero(np.ones(n_envs, bool) if active is None else active)
            rows = rows[rows < len(self.episodes)]  # spare envs of a short batch carry no episode
            keys = [k for k in obs if k.startswith("observation.")]
            self.parts.append(
                Frames(
                    {k: np.array(np.asarray(obs[k])[rows]) for k in keys},
                    [str(obs["task"][i]) for i in rows],
                    self.episodes[rows],
                    np.full(len(rows), self.t, np.int64),
                )
            )
        self.t += 1
        return super().act(obs, n_envs, active)

    def frames(self) -> Frames:
        if not self.parts:
            raise ValueError("no frames were recorded: the rollouts ran no step")
        return Frames(
            {k: np.concatenate([p.obs[k] for p in self.parts]) for k in self.parts[0].obs},
            [t for p in self.parts for t in p.task],
            np.concatenate([p.episode for p in self.parts]),
            np.concatenate([p.frame_index for p in self.parts]),
        )


def rollout_frames(
    policy: AVAPolicy,
    tasks: list[str],
    episodes_per_task: int,
    seed: int,
    n_envs: int,
    max_steps: int,
    progress: bool = True,
    async_: bool = True,
) -> tuple[Frames, dict]:
    """Run `episodes_per_task` full-depth episodes of each task; their re-planning frames and a summary
    (episodes, success rate, frames, seconds). The policy's exit rule is restored afterwards."""
    import gymnasium as gym

    from avavla.envs import EnvConfig, calibration_seed
    from avavla.envs.vector import make_vector_env
    from avavla.evaluation.evaluate import make_eval_env, run_batch

    c = policy.config
    every = 1 if c.temporal_ensemble > 0 else c.n_action_steps
    recorder = FrameRecorder(policy, every, c.action_dim)
    env_cfg = EnvConfig(task=tasks[0], image_size=c.image_size, cameras=tuple(c.cameras), max_steps=max_steps)
    saved = (policy.tau, policy.min_steps, policy.max_steps)
    policy.set_exit(tau=NEVER_EXIT_TAU)  # the rollouts run every iteration
    was_training = policy.training
    policy.eval()
    started, successes, episode = time.perf_counter(), [], 0
    width = min(n_envs, episodes_per_task)
    venv = make_vector_env(
        env_cfg, width, async_=async_, autoreset_mode=gym.vector.AutoresetMode.DISABLED, env_fn=make_eval_env
    )
    bar = tqdm(total=len(tasks) * episodes_per_task, desc="calibration rollouts", unit="ep", disable=not progress)
    try:
        with torch_threads(1):  # one torch thread beside the env workers, as evaluation runs
            for task in tasks:
                venv.call("set_task", task)
                for start in range(0, episodes_per_task, width):
                    n = min(width, episodes_per_task - start)
                    ids = np.arange(episode, episode + n)
                    recorder.start(ids)
                    res = run_batch(venv, recorder, [calibration_seed(seed, int(i)) for i in ids], max_steps)
                    successes += res.successes
                    episode += n
                    bar.update(n)
    finally:
        bar.close()
        venv.close()
        policy.set_exit(*saved)
        policy.reset()
        policy.train(was_training)
    frames = recorder.frames()
    summary = {
        "episodes": episode,
        "success_rate": float(np.mean(successes)),
        "n_frames": len(frames),
        "replan_every": every,
        "max_steps": max_steps,
        "seconds": time.perf_counter() - started,
    }
    return frames, summary


def split_by_episode(frames: Frames) -> tuple[Frames, Frames]:
    """Even episodes (gate training) and odd ones (the held-out risk test): no episode is in both."""
    odd = frames.episode % 2 == 1
    return frames.select(np.flatnonzero(~odd)), frames.select(np.flatnonzero(odd))
