"""eval_info.json: lerobot-eval's schema, written by `evaluate` and read by compare, plot, demo, experiments.

    {"per_task": [{"task_group": "hard", "task_id": 3, "task": "pick-place-v3",
                   "metrics": {"sum_rewards": [...], "max_rewards": [...], "successes": [...],
                               "video_paths": [...], "seeds": [...], "episode_lengths": [...],
                               "pc_success", "n_episodes", "n_success", "pc_success_ci95"}}, ...],
     "per_group": {"hard": {"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes", "n_success",
                            "pc_success_ci95", "video_paths"}},
     "overall": {... the same keys, plus "eval_s", "eval_ep_s" and "pc_success_group_mean"},
     "config": {"suite", "tasks": [{"task", "task_group", "task_id"} for every task of the suite], ...},
     "ava": {reasoning iterations per step, exit scores, latency: what only AVA-VLA / CoT policies report}}

`per_task`, `per_group` and `overall` carry lerobot-eval's keys (lerobot 0.4: `task_group` / `task_id`
/ `metrics`, `avg_sum_reward`, `pc_success`, `eval_s`, ...); `task_id` is the task's index in its
difficulty group (`avavla.envs.GROUPS`), and `task` names it. The per-episode `seeds` make runs
pairable episode by episode (`avavla compare`). Files written before this schema held `per_task` as
a dict {task: {"successes", "seeds", "pc_success", ...}}; `task_metrics` reads both.
"""

from __future__ import annotations

import math

import numpy as np

from avavla.envs import GROUPS, task_group
from avavla.envs.libero.suites import is_libero_suite, parse_task_ref

Z95 = 1.959964


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a rate, in percent."""
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # exactly, the interval holds p and lies in [0, 1]; rounding can put the upper end of 10/10 under 1
    return 100 * max(0.0, min(centre - half, p)), 100 * min(1.0, max(centre + half, p))


def success_summary(successes: list[bool]) -> dict:
    """pc_success, n_episodes, n_success and the 95% Wilson interval of a list of episode outcomes."""
    n, k = len(successes), int(sum(bool(s) for s in successes))
    return {
        "pc_success": 100.0 * k / n if n else float("nan"),
        "n_episodes": n,
        "n_success": k,
        "pc_success_ci95": list(wilson(k, n)) if n else [float("nan"), float("nan")],
    }


def task_ref(task: str) -> dict:
    """{"task", "task_group", "task_id"} of a Meta-World task (task_id: its index in its difficulty group)
    or a LIBERO task 'libero_goal:3' (group: its suite, task_id: its index in LIBERO's order)."""
    if is_libero_suite(task):
        suite, index = parse_task_ref(task)
        return {"task": task, "task_group": suite, "task_id": index}
    group = task_group(task)
    return {"task": task, "task_group": group, "task_id": GROUPS[group].index(task)}


def task_entry(task: str, metrics: dict) -> dict:
    """One `per_task` entry; metrics holds the per-episode lists (successes, sum_rewards, ...)."""
    ref = task_ref(task)
    return {
        "task_group": ref["task_group"],
        "task_id": ref["task_id"],
        "task": task,
        "metrics": {**metrics, **success_summary(metrics["successes"])},
    }


def aggregate(entries: list[dict]) -> dict:
    """lerobot's aggregate keys over the episodes of `entries` (per_task entries)."""
    m = [e["metrics"] for e in entries]
    pooled = lambda key: [v for x in m for v in x.get(key, [])]  # noqa: E731
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {
        "avg_sum_reward": mean(pooled("sum_rewards")),
        "avg_max_reward": mean(pooled("max_rewards")),
        **success_summary(pooled("successes")),
        "video_paths": pooled("video_paths"),
    }


def summarise(per_task: list[dict]) -> tuple[dict, dict]:
    """(per_group, overall) from the per_task entries; overall adds the unweighted mean over groups
    (`pc_success_group_mean`, the figure published MT50 tables report)."""
    groups: dict[str, list[dict]] = {}
    for entry in per_task:
        groups.setdefault(entry["task_group"], []).append(entry)
    per_group = {g: aggregate(entries) for g, entries in groups.items()}
    overall = aggregate(per_task)
    overall["pc_success_group_mean"] = float(np.mean([g["pc_success"] for g in per_group.values()]))
    return per_group, overall


def reasoning_report(info: dict) -> dict | None:
    """The "ava" section of an eval_info.json when its policy reported reasoning (mean_reasoning_steps,
    reasoning_unit, control_steps, latency_ms, ...); None for BC-only policies and older files."""
    ava = info.get("ava") if isinstance(info, dict) else None
    return ava if isinstance(ava, dict) and "mean_reasoning_steps" in ava else None


def task_metrics(info: dict) -> dict[str, dict]:
    """{task name: metrics} of an eval_info.json in this schema or the dict form written before it."""
    per_task = info["per_task"]
    if isinstance(per_task, dict):  # before lerobot's schema: {task: {"successes", "seeds", ...}}
        return {task: dict(res) for task, res in per_task.items()}
    out = {}
    for entry in per_task:
        name = entry.get("task")
        if name is None:  # a file written by lerobot-eval itself: no names, only group and index
            name = f"{entry['task_group']}_{entry['task_id']}"
        out[name] = dict(entry["metrics"])
    return out
