"""`avavla compare`: success rates of several evaluations side by side, with 95% intervals.

Each row is one policy: `LABEL=DIR[,DIR...]`, one `avavla eval --out DIR` folder per training
seed (or per evaluation seed); `DIR+DIR` joins the folders of one seed (say its evaluation sets 0 and
1) into one. A row's rate pools its episodes (Wilson interval); with two or more seeds the per-seed
rates also give a t-interval over seeds, the spread a reader should trust when training seeds differ.
Every row after the first is compared with the first on the same episodes: folder i of a row is
paired with folder i of the baseline, episode by episode (same task, same episode seed), and the
difference gets a paired bootstrap interval over those episode pairs (it holds the training seeds
fixed), and with two or more seeds a t-interval over the seeds' paired differences (it does not).
The pairs it rests on are counted too: episodes the row wins (succeeds where the baseline fails) and
loses. Pairing narrows the interval only when the two policies mostly agree; when wins + losses come
near what independent outcomes would give, the episode is not what decides success, and the paired
interval is as wide as an unpaired one.
Rows whose episodes or seeds do not match the baseline's are refused rather than compared unpaired.
When evaluations report reasoning (AVA-VLA, CoT), two columns follow: reasoning per control step
(iterations or tokens, averaged over the row's control steps) and the policy's p50 milliseconds per
call inside the evaluation loop (one batch of the eval's envs, under whatever else ran: a
side-by-side latency comes from `avavla bench latency`). A tau sweep is one row per `--tau`.
`--by group` gives one column per Meta-World difficulty group instead of one per task, and the
unweighted mean over groups that published MT50 tables report (easy / medium / hard / very hard, mean).
`--tasks` keeps only the named tasks' episodes of every folder, so a single-task evaluation pairs with
the same task inside a suite evaluation; a folder that loses tasks shows "-" for reasoning and latency,
which its eval_info.json reports over all its tasks.
`--lengths` adds how fast rows succeed: the median env steps of a row's successful episodes, and against the
baseline the paired mean difference in steps over the episodes that both succeed (bootstrap 95%). A
discounted return pays speed as well as success, so an RL row can trade one for the other.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avavla.envs.suites import GROUPS, task_group
from avavla.evaluation.schema import Z95, reasoning_report, task_metrics, wilson

# two-sided 95% Student t quantiles by degrees of freedom (for intervals over a few seeds)
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


@dataclass
class Run:
    """One eval_info.json (either schema, evaluation/schema.py): episodes by (task, episode seed) -> success (0/1)."""

    path: Path
    episodes: dict[tuple[str, int], int]
    reasoning: dict | None = None  # eval_info's "ava": mean_reasoning_steps, control_steps, latency_ms, ...
    lengths: dict[tuple[str, int], int] | None = None  # env steps per episode (None: the file has none)
    seed: int = 0  # which of its row's seeds the folder belongs to (`+` joins folders of one seed)


def load_run(folder: str | Path) -> Run:
    path = Path(folder) / "eval_info.json"
    if not path.is_file():
        raise ValueError(f"{folder}: no eval_info.json (expected the --out folder of `avavla eval`)")
    try:
        info = json.loads(path.read_text())
        metrics = task_metrics(info)
        episodes = {
            (task, int(s)): int(bool(ok))
            for task, res in metrics.items()
            for s, ok in zip(res["seeds"], res["successes"], strict=True)
        }
        lengths = None
        if all("episode_lengths" in res for res in metrics.values()):
            lengths = {
                (task, int(s)): int(n)
                for task, res in metrics.items()
                for s, n in zip(res["seeds"], res["episode_lengths"], strict=True)
            }
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not an eval_info.json written by `avavla eval` ({exc})") from None
    if not episodes:
        raise ValueError(f"{path}: holds no episodes")
    return Run(path, episodes, reasoning_report(info), lengths)


def only_tasks(run: Run, tasks: set[str]) -> Run:
    """run restricted to the episodes of `tasks`; its reasoning report is dropped when that removes any."""
    kept = {key: ok for key, ok in run.episodes.items() if key[0] in tasks}
    if not kept:
        held = sorted({t for t, _ in run.episodes})
        raise ValueError(f"{run.path} holds no episodes of --tasks {sorted(tasks)} (it holds {held})")
    lengths = None if run.lengths is None else {key: run.lengths[key] for key in kept}
    return Run(run.path, kept, run.reasoning if len(kept) == len(run.episodes) else None, lengths, run.seed)


def length_cells(base: list[Run], runs: list[Run], first: bool) -> list[str]:
    """[median steps of the row's successes, paired mean steps vs the baseline where both succeed]."""
    if any(r.lengths is None for r in base + runs):
        return ["-", "-"]
    won = [r.lengths[k] for r in runs for k, ok in r.episodes.items() if ok]
    median = f"{np.median(won):.0f}" if won else "-"
    if first:
        return [median, "-"]
    both = [
        (ra.lengths[k], rb.lengths[k])
        for ra, rb in zip(base, runs)
        for k in ra.episodes
        if ra.episodes[k] and rb.episodes.get(k)
    ]
    if not both:
        return [median, "-"]
    mean, lo, hi = bootstrap_mean(np.array([b - a for a, b in both]))
    return [median, f"{mean:+.1f} ({lo:+.1f} to {hi:+.1f}), {len(both)} ep."]


def control_steps(reasoning: dict) -> int:
    """An evaluation's control steps, its weight when reasoning is pooled (at least 1: older files lack the count)."""
    return max(int(reasoning.get("control_steps") or 0), 1)


def mean_reasoning(runs: list[Run]) -> float | None:
    """Reasoning per control step over the runs, weighted by their control steps; None if any reports none."""
    told = [r.reasoning for r in runs if r.reasoning]
    if not told or len(told) < len(runs):
        return None
    weights = [control_steps(a) for a in told]
    return sum(w * float(a["mean_reasoning_steps"]) for w, a in zip(weights, told)) / sum(weights)


def reasoning_cells(runs: list[Run]) -> list[str]:
    """[reasoning per control step, p50 ms per policy call] of a row, "-" where its evaluations report none."""
    mean = mean_reasoning(runs)
    if mean is None:
        return ["-", "-"]
    told = [r.reasoning for r in runs if r.reasoning]
    unit = told[0].get("reasoning_unit", "iterations")
    p50s = [float(a["latency_ms"]["p50"]) for a in told if isinstance(a.get("latency_ms"), dict)]
    return [f"{mean:.2f} {unit}", f"{np.mean(p50s):.2f}" if len(p50s) == len(told) else "-"]


def t_interval(values: list[float], low: float = 0.0, high: float = 100.0) -> tuple[float, float] | None:
    """95% t-interval of a mean over seeds, clipped to [low, high] (rates in percent); None for fewer than 2 values."""
    if len(values) < 2:
        return None
    m, s = float(np.mean(values)), float(np.std(values, ddof=1))
    half = T95.get(len(values) - 1, Z95) * s / math.sqrt(len(values))
    return max(low, m - half), min(high, m + half)


def bootstrap_mean(d: np.ndarray, n_boot: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of d with a 95% bootstrap interval over its entries (episode pairs)."""
    d = np.asarray(d, np.float64)
    means = d[np.random.default_rng(seed).integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def paired_diff(a: np.ndarray, b: np.ndarray, n_boot: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of b - a in points with a 95% bootstrap interval over episode pairs."""
    mean, lo, hi = bootstrap_mean(b - a, n_boot, seed)
    return 100 * mean, 100 * lo, 100 * hi


def paired_arrays(base: list[Run], row: list[Run]) -> tuple[np.ndarray, np.ndarray]:
    if len(base) != len(row):
        raise ValueError(
            f"cannot pair {len(row)} folders with the baseline's {len(base)}: give one per seed, in the same order"
        )
    a, b = [], []
    for ra, rb in zip(base, row):
        if ra.episodes.keys() != rb.episodes.keys():
            raise ValueError(
                f"{rb.path} and {ra.path} hold different episodes (tasks or seeds differ): "
                "evaluate both with the same --suite, --episodes-per-task and --seed"
            )
        keys = sorted(ra.episodes)
        a += [ra.episodes[k] for k in keys]
        b += [rb.episodes[k] for k in keys]
    return np.asarray(a), np.asarray(b)


def seed_rates(runs: list[Run]) -> list[float]:
    """Success (%) of each of a row's seeds, pooling the folders joined into it."""
    seeds = sorted({r.seed for r in runs})
    return [100 * float(np.mean([v for r in runs if r.seed == s for v in r.episodes.values()])) for s in seeds]


def seed_diffs(base: list[Run], row: list[Run], diff: np.ndarray) -> list[float]:
    """Per seed, the mean (points) of diff = row - base over paired_arrays(base, row)'s episode pairs."""
    if [r.seed for r in base] != [r.seed for r in row]:
        raise ValueError(
            "the row's folders are joined into seeds differently from the baseline's: "
            "give both the same DIR+DIR,DIR+DIR layout"
        )
    owner = np.repeat([r.seed for r in row], [len(r.episodes) for r in row])  # paired_arrays goes folder by folder
    return [100 * float(np.mean(diff[owner == s])) for s in np.unique(owner)]


def parse_row(spec: str) -> tuple[str, list[Run]]:
    """LABEL=DIR[+DIR...][,DIR[+DIR...]...]: commas separate seeds, `+` joins the folders of one seed."""
    label, sep, dirs = spec.partition("=")
    groups = [[d for d in group.split("+") if d] for group in dirs.split(",") if group]
    if not sep or not label or not groups or not all(groups):
        raise ValueError(f"row {spec!r}: expected LABEL=DIR[+DIR...][,DIR[+DIR...]...]")
    runs = []
    for seed, group in enumerate(groups):
        held: set[tuple[str, int]] = set()
        for d in group:
            run = load_run(d)
            if held & run.episodes.keys():
                raise ValueError(
                    f"row {label!r}: {d} repeats episodes (task, episode seed) of the folders joined to it with '+': "
                    "join evaluations of other episode seeds (e.g. --seed 0 and --seed 1)"
                )
            held |= run.episodes.keys()
            run.seed = seed
            runs.append(run)
    return label, runs


def rate_of(runs: list[Run], tasks: set[str]) -> float | None:
    """Pooled success (%) of a row's episodes of `tasks`; None when it has none."""
    ok = [v for r in runs for (t, _), v in r.episodes.items() if t in tasks]
    return 100 * float(np.mean(ok)) if ok else None


def columns(rows: list[tuple[str, list[Run]]], by: str) -> dict[str, set[str]]:
    """Column name -> the tasks it pools: one per task, or one per difficulty group (in GROUPS' order)."""
    tasks = sorted({t for _, runs in rows for r in runs for t, _ in r.episodes})
    if by == "task":
        return {t: {t} for t in tasks}
    if by != "group":
        raise ValueError(f"--by {by!r}: expected 'task' or 'group'")
    try:
        groups = {t: task_group(t) for t in tasks}
    except ValueError as exc:
        raise ValueError(f"--by group needs Meta-World tasks: {exc}") from None
    return {g: {t for t in tasks if groups[t] == g} for g in GROUPS if g in groups.values()}


def table(rows: list[tuple[str, list[Run]]], by: str = "task", lengths: bool = False) -> str:
    cols = columns(rows, by)
    names = list(cols) + (["mean of groups"] if by == "group" else [])
    base = rows[0][0]
    head = ["policy", "episodes", "success (95% Wilson)", "over seeds (95% t)", f"vs {base} (paired 95%)"]
    head += [f"vs {base} over seeds (95% t)", f"episodes won / lost vs {base}"]
    reasons = any(r.reasoning for _, runs in rows for r in runs)
    if reasons:
        head += ["reasoning / step", "ms / call (p50, in the eval loop)"]
    if lengths:
        head += ["steps to success (median)", f"steps vs {rows[0][0]} where both succeed (paired 95%)"]
    lines = ["| " + " | ".join(head + names) + " |", "|" + " --- |" * (len(head) + len(names))]
    for i, (label, runs) in enumerate(rows):
        ok = [v for r in runs for v in r.episodes.values()]
        lo, hi = wilson(sum(ok), len(ok))
        per_seed = seed_rates(runs)
        ti = t_interval(per_seed)
        seeds = f"{np.mean(per_seed):.1f} ({ti[0]:.1f} to {ti[1]:.1f})" if ti else "-"
        diff = diff_seeds = won_lost = "-"
        if i:
            a, b = paired_arrays(rows[0][1], runs)
            d, dlo, dhi = paired_diff(a, b)
            diff = f"{d:+.1f} ({dlo:+.1f} to {dhi:+.1f})"
            delta = b - a  # per episode pair: +1 won, -1 lost, 0 agree
            won_lost = f"{int(np.sum(delta > 0))} / {int(np.sum(delta < 0))}"
            per_seed_diff = seed_diffs(rows[0][1], runs, delta)
            td = t_interval(per_seed_diff, -100.0, 100.0)
            diff_seeds = f"{np.mean(per_seed_diff):+.1f} ({td[0]:+.1f} to {td[1]:+.1f})" if td else "-"
        rates = [rate_of(runs, tasks) for tasks in cols.values()]
        if by == "group":  # published tables average the groups, not the episodes
            told = [x for x in rates if x is not None]
            rates.append(float(np.mean(told)) if len(told) == len(cols) else None)
        digits = 1 if by == "group" else 0
        per_task = ["-" if x is None else f"{x:.{digits}f}" for x in rates]
        extra = reasoning_cells(runs) if reasons else []
        if lengths:  # rows that do not pair with the baseline were refused by the success column above
            extra += length_cells(rows[0][1], runs, first=not i)
        lines.append(
            f"| {label} | {len(ok)} | {100 * np.mean(ok):.1f} ({lo:.1f}-{hi:.1f}) | {seeds} | {diff} | {diff_seeds} | "
            + " | ".join([won_lost] + extra + per_task)
            + " |"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="avavla compare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "rows",
        nargs="+",
        metavar="LABEL=DIR[+DIR...][,DIR...]",
        help="the first row is the baseline; commas separate seeds, + joins the folders of one seed",
    )
    p.add_argument(
        "--by",
        choices=("task", "group"),
        default="task",
        help="columns: one per task (default), or one per Meta-World difficulty group and their mean (MT50 tables)",
    )
    p.add_argument(
        "--tasks",
        help="comma-separated task names: compare only their episodes (e.g. one task of a suite evaluation)",
    )
    p.add_argument(
        "--lengths",
        action="store_true",
        help="add the median steps to success and the paired step difference where both rows succeed",
    )
    p.add_argument("--out", help="also write the markdown table to this file")
    return p


def cli_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        rows = [parse_row(spec) for spec in args.rows]
        if args.tasks is not None:
            tasks = {t for t in args.tasks.split(",") if t}
            if not tasks:
                raise ValueError(f"--tasks {args.tasks!r}: expected comma-separated task names")
            held = {t for _, runs in rows for r in runs for t, _ in r.episodes}
            if tasks - held:
                raise ValueError(
                    f"--tasks names {sorted(tasks - held)}, which no folder holds (they hold {sorted(held)})"
                )
            rows = [(label, [only_tasks(r, tasks) for r in runs]) for label, runs in rows]
        text = table(rows, args.by, args.lengths)
    except ValueError as exc:
        print(f"avavla compare: {exc}", file=sys.stderr)
        return 2
    print(text)
    print(f"\nreproduce: avavla compare {' '.join(shlex.quote(a) for a in argv)}")
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0
