"""Vectorised Meta-World envs: one process per env with the spawn start method.

The default fork start method hangs with OSMesa (threads inside the GL library), so workers
are spawned (measured on the project's 2-core machine: 2 spawned workers ~148 frames/s vs ~92 for
one env in-process; docs/architecture.md, "Machine facts").
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
import warnings
from collections.abc import Callable, Sequence

import gymnasium as gym

from avavla.envs.metaworld_env import EnvConfig, make_env


def _configs(tasks_or_cfgs, n_envs: int | None) -> list[EnvConfig]:
    # a config is any dataclass (EnvConfig, or LiberoEnvConfig with env_fn=make_libero_env); a str is a task
    single = isinstance(tasks_or_cfgs, str) or dataclasses.is_dataclass(tasks_or_cfgs)
    items = [tasks_or_cfgs] if single else list(tasks_or_cfgs)
    if not items:
        raise ValueError("tasks_or_cfgs must name at least one task or EnvConfig, got an empty list")
    cfgs = [EnvConfig(task=c) if isinstance(c, str) else c for c in items]
    n_envs = len(cfgs) if n_envs is None else n_envs
    if not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive int, got {n_envs!r}")
    return list(itertools.islice(itertools.cycle(cfgs), n_envs))  # repeat the list to fill n_envs


def _spawned_env(cfg: EnvConfig, env_fn: Callable[[EnvConfig], gym.Env], lp_threads: int) -> gym.Env:
    # llvmpipe starts one raster thread per core in every process; N workers on N cores would
    # run N*N threads. Read when the first GL context is made, so setting it here is in time.
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))
    return env_fn(cfg)


def make_vector_env(
    tasks_or_cfgs: str | EnvConfig | Sequence[str | EnvConfig],
    n_envs: int | None = None,
    async_: bool = True,
    autoreset_mode: gym.vector.AutoresetMode = gym.vector.AutoresetMode.NEXT_STEP,
    env_fn: Callable[[EnvConfig], gym.Env] = make_env,
) -> gym.vector.VectorEnv:
    """`n_envs` envs (default: one per item), cycling through the given tasks or configs.

    Async (one spawned process per env) unless `async_=False` or `n_envs == 1`; if worker
    processes cannot start, falls back to in-process `SyncVectorEnv` with a warning.
    `env_fn(cfg)` builds each env; for async envs it must be a module-level (picklable) function.
    """
    cfgs = _configs(tasks_or_cfgs, n_envs)
    if async_ and len(cfgs) > 1:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        lp_threads = max(1, cores // len(cfgs))
        fns = [functools.partial(_spawned_env, cfg, env_fn, lp_threads) for cfg in cfgs]
        try:
            return gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=autoreset_mode)
        except (OSError, RuntimeError, EOFError) as err:
            warnings.warn(f"AsyncVectorEnv failed ({err!r}); falling back to SyncVectorEnv", stacklevel=2)
    return gym.vector.SyncVectorEnv([functools.partial(env_fn, cfg) for cfg in cfgs], autoreset_mode=autoreset_mode)
