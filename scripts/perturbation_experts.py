"""How much does each perturbation change the task itself? The scripted experts' success under it.

The experts act on the simulator's full state, so visual perturbations do not reach them; what this
measures is the physical and action-level ones (object_mass, joint_friction, action_noise, and the
embodiment proxies): whether a severity makes the task harder for a controller that sees everything.
No images are rendered, so a severity sweep over MT10 takes seconds per condition. It is how
`envs/perturbations.py`'s revision-2 definitions were sized (revision 1's mass, friction and noise
changed nothing at their maximum).

    python scripts/perturbation_experts.py --suite mt10 --episodes-per-task 5 \\
        --perturb clean object_mass=3 joint_friction=3 action_noise=4
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import numpy as np


def expert_success(task: str, perturb: str, episodes: int, max_steps: int) -> tuple[int, float]:
    """(successes, mean steps to success) of `task`'s expert over held-out episode seeds 10,000 + e."""
    from avavla.data.expert import make_expert, run_expert_episode
    from avavla.envs import EnvConfig, make_env
    from avavla.envs.seeding import eval_episode_seed

    perturbations = () if perturb == "clean" else (perturb,)
    env = make_env(EnvConfig(task=task, cameras=(), max_steps=max_steps, perturbations=perturbations))
    expert, steps = make_expert(env.unwrapped.task), []
    try:
        for e in range(episodes):
            episode, success = run_expert_episode(env, expert, eval_episode_seed(0, e), max_steps)
            if success:
                steps.append(episode.length)
    finally:
        env.close()
    return len(steps), float(np.mean(steps)) if steps else float("nan")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="mt10", help="Meta-World suite or comma list of tasks")
    p.add_argument("--episodes-per-task", type=int, default=5)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument(
        "--perturb", nargs="+", default=["clean"], help="'clean' or name=severity[:seed], one condition each"
    )
    args = p.parse_args(argv)
    from avavla.envs.perturbations import PerturbationSpec, spec_text
    from avavla.envs.suites import resolve_suite

    tasks = resolve_suite(args.suite)
    # parsed (bad names and severities fail) before any episode runs
    labels = {cond: cond if cond == "clean" else spec_text(PerturbationSpec.parse(cond)) for cond in args.perturb}
    print("command: python scripts/perturbation_experts.py " + shlex.join(sys.argv[1:] if argv is None else argv))
    print(f"| condition | success (of {len(tasks) * args.episodes_per_task}) | mean steps | worst tasks | seconds |")
    print("| --- | --- | --- | --- | --- |")
    for cond, label in labels.items():
        t0 = time.perf_counter()
        per_task = {t: expert_success(t, cond, args.episodes_per_task, args.max_steps) for t in tasks}
        wins = sum(w for w, _ in per_task.values())
        steps = np.nanmean([s for _, s in per_task.values()])
        worst = ", ".join(
            f"{t.removesuffix('-v3')} {w}" for t, (w, _) in sorted(per_task.items(), key=lambda kv: kv[1][0])[:3]
        )
        print(f"| {label} | {wins} | {steps:.0f} | {worst} | {time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()
