"""`avavla bench envs`: rendered frames/s of one env in-process vs N spawned workers, next to physics only.

A "frame" is one env step including rendering every selected camera; the vector rate counts
frames of all workers together. Target: >= 1.5x with 2 workers on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import time

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avavla bench envs", description=__doc__)
    p.add_argument("--task", default="pick-place-v3")
    p.add_argument("--workers", type=int, default=2, help="processes of the vector env")
    p.add_argument("--steps", type=int, default=300, help="timed steps per env")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--cameras", default="corner2", help="comma-separated camera names")
    p.add_argument("--json", metavar="PATH", help="also write the figures here")
    return p


def _actions(n: int, steps: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, 4)).astype(np.float32)  # (T, N, 4)


def bench_single(cfg, steps: int) -> float:
    """Steps/s of one env in this process."""
    from avavla.envs import MetaWorldEnv

    env = MetaWorldEnv(cfg)
    env.reset(seed=0)
    actions = _actions(1, steps)
    for a in actions[:10]:  # warm-up: first renders allocate GL buffers
        env.step(a[0])
    start = time.perf_counter()
    for a in actions:
        env.step(a[0])
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def bench_vector(cfg, workers: int, steps: int) -> float:
    """Total steps/s of `workers` spawned env processes stepped in lockstep."""
    from avavla.envs import make_vector_env

    venv = make_vector_env(cfg, workers, async_=True)
    venv.reset(seed=list(range(workers)))
    actions = _actions(workers, steps)
    for a in actions[:10]:
        venv.step(a)
    start = time.perf_counter()
    for a in actions:
        venv.step(a)
    rate = workers * steps / (time.perf_counter() - start)
    venv.close()
    return rate


def cli_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from avavla.envs import EnvConfig

    # Long enough that no episode ends inside the timed window.
    cfg = EnvConfig(task=args.task, image_size=args.image_size, max_steps=args.steps + 100,
                    cameras=tuple(c for c in args.cameras.split(",") if c))
    physics = bench_single(EnvConfig(task=cfg.task, cameras=(), max_steps=cfg.max_steps), args.steps)
    single = bench_single(cfg, args.steps)
    vector = bench_vector(cfg, args.workers, args.steps)
    result = {
        "task": cfg.task, "cameras": list(cfg.cameras), "image_size": list(cfg.image_size), "steps": args.steps,
        "physics_only_steps_per_s": physics, "single_frames_per_s": single,
        f"vector_{args.workers}_frames_per_s": vector, "workers": args.workers, "speedup": vector / single,
        # Shared machines are noisy: the load average says how much else was running.
        "machine": {"cpus": _cpus(), "python": platform.python_version(), "loadavg_1min": os.getloadavg()[0],
                    "lp_num_threads": os.environ.get("LP_NUM_THREADS")},
        "command": "avavla bench envs " + shlex.join(argv),
    }
    print(f"physics only          {physics:8.1f} steps/s")
    print(f"1 env, in-process     {single:8.1f} frames/s  ({','.join(cfg.cameras)} at {args.image_size}px)")
    print(f"{args.workers} workers (spawn)     {vector:8.1f} frames/s  = {vector / single:.2f}x")
    print(f"load average {result['machine']['loadavg_1min']:.2f} on {result['machine']['cpus']} cpus")
    print(f"reproduce: {result['command']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
