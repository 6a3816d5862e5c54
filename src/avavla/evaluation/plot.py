"""`avavla plot RUN_DIR`: PNG plots of a training run beside its log.

Writes into RUN_DIR/plots/:
- `curves_<stage>.png`: every numeric metric of `log.jsonl` against the stage's step (PPO: against
  env steps, so success and reasoning iterations read as a function of experience);
- `calibration.png` (when Stage 4 ran): certified risk and mean reasoning iterations against the
  exit threshold tau, from `calibrate/calibration.json`, with the chosen tau marked.
`--evals LABEL=DIR ...` adds `success.png`: success per task of several `avavla eval` folders, and
`frontier.png` where two or more of them report reasoning (AVA-VLA, CoT): overall success (95%
Wilson bars) against mean reasoning per control step, e.g. one `avavla eval --tau T` per threshold.
`LABEL=DIR_A+DIR_B` pools evaluations of other episode seeds (`--seed 0`, `--seed 1`) into one bar / point,
as `avavla compare` does.
Needs matplotlib (`pip install 'avavla[plot]'`).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from collections import defaultdict
from pathlib import Path

from avavla.evaluation.compare import Run, control_steps, load_run, mean_reasoning
from avavla.evaluation.schema import reasoning_report, success_summary, task_metrics

# metrics whose panels come first when a stage logs them (the rest follow in log order)
FIRST = ("charts/success_rate", "charts/mean_reasoning_iterations", "loss", "val/loss", "losses/policy_loss")


def pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display on a server or in CI
        import matplotlib.pyplot as plt
    except ModuleNotFoundError:
        raise SystemExit("avavla plot needs matplotlib: pip install 'avavla[plot]'") from None
    return plt


def read_log(path: Path) -> dict[str, list[dict]]:
    """log.jsonl rows grouped by stage; a line cut by a kill is skipped, a later row for a step replaces an
    earlier one."""
    stages: dict[str, dict[int, dict]] = defaultdict(dict)
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "stage" in row and "step" in row:
            stages[row["stage"]][int(row["step"])] = row
    return {stage: [rows[s] for s in sorted(rows)] for stage, rows in stages.items()}


def numeric_series(rows: list[dict], x_key: str) -> dict[str, tuple[list[float], list[float]]]:
    series: dict[str, tuple[list, list]] = {}
    for row in rows:
        x = row.get(x_key, row["step"])
        for k, v in row.items():
            if k in ("stage", "step", "time", x_key) or isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            if math.isfinite(v):
                xs, ys = series.setdefault(k, ([], []))
                xs.append(x), ys.append(v)
    order = [k for k in FIRST if k in series] + [k for k in series if k not in FIRST]
    return {k: series[k] for k in order}


PER_TASK = "charts/success_rate/"  # Stage 3's rollout success of each task (a few episodes an iteration)


def rolling_mean(ys: list[float], window: int) -> list[float]:
    """The mean of each point and the window - 1 before it (fewer at the start)."""
    windows = (ys[max(0, i - window + 1) : i + 1] for i in range(len(ys)))
    return [sum(w) / len(w) for w in windows]


def panels(series: dict, window: int = 5) -> list[tuple[str, dict[str, tuple[list, list]]]]:
    """(title, {label: (xs, ys)}) per panel: one curve each, except the per-task success rates, which
    share one panel (rolling means over `window` iterations, after the overall rate's panel)."""
    per_task = {
        k[len(PER_TASK) :]: (xs, rolling_mean(ys, window)) for k, (xs, ys) in series.items() if k.startswith(PER_TASK)
    }
    out = [(k, {k: v}) for k, v in series.items() if not k.startswith(PER_TASK)]
    if per_task:
        at = next((i + 1 for i, (k, _) in enumerate(out) if k == "charts/success_rate"), len(out))
        out.insert(at, (f"success rate per task (mean of {window} iterations)", per_task))
    return out


def curves_title(stage: str, out: Path) -> str:
    """The figure title, e.g. `ppo (s0-grp)`: the stage and the run folder's name (out is <run>/plots)."""
    return f"{stage} ({out.resolve().parent.name})"


def plot_curves(plt, stage: str, rows: list[dict], out: Path) -> Path:
    x_key = "charts/env_steps" if any("charts/env_steps" in r for r in rows) else "step"
    figure = panels(numeric_series(rows, x_key))
    cols = min(4, max(1, len(figure)))
    nrows = max(1, math.ceil(len(figure) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 2.6 * nrows), squeeze=False)
    for ax, (name, curves) in zip(axes.flat, figure):
        for label, (xs, ys) in curves.items():
            ax.plot(xs, ys, marker="." if len(xs) < 50 else None, label=label if len(curves) > 1 else None)
        if len(curves) > 1:
            ax.legend(fontsize=6)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("env steps" if x_key != "step" else "step", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(figure) :]:
        ax.axis("off")
    fig.suptitle(curves_title(stage, out))
    fig.tight_layout()
    path = out / f"curves_{stage}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_calibration(plt, result: dict, out: Path) -> Path:
    rows = sorted(result["sweep"], key=lambda r: r["tau"])
    taus = [r["tau"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(taus, [r["risk"] for r in rows], label="risk (deviation > epsilon)", color="tab:red")
    ax.set_xlabel("exit threshold tau")
    ax.set_ylabel("risk on held-out frames")
    ax2 = ax.twinx()
    ax2.plot(taus, [r["mean_steps"] for r in rows], label="mean reasoning iterations", color="tab:blue")
    ax2.set_ylabel("mean reasoning iterations")
    if result.get("tau") is not None:
        ax.axvline(result["tau"], color="gray", ls="--", lw=1)
        ax.set_title(f"chosen tau = {result['tau']:.4g} ({result.get('tau_source', '')})", fontsize=9)
    fig.legend(loc="upper center", fontsize=8, ncol=2)
    fig.tight_layout()
    path = out / "calibration.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_success(plt, evals: list[tuple[str, dict]], out: Path, name: str = "success.png") -> Path:
    """Success per task of eval_info.json dicts (either schema), one bar per evaluation."""
    per_task = [(label, task_metrics(info)) for label, info in evals]
    tasks = sorted({t for _, metrics in per_task for t in metrics})
    width = 0.8 / len(evals)
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(tasks) * len(evals)), 3.8))
    for i, (label, metrics) in enumerate(per_task):
        ys = [metrics.get(t, {}).get("pc_success", float("nan")) for t in tasks]
        ax.bar([j + i * width for j in range(len(tasks))], ys, width, label=label)
    ax.set_xticks(
        [j + 0.4 - width / 2 for j in range(len(tasks))],
        [t.removesuffix("-v3") for t in tasks],
        rotation=45,
        ha="right",
        fontsize=8,
    )
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_frontier(plt, evals: list[tuple[str, dict]], out: Path, name: str = "frontier.png") -> Path | None:
    """Overall success (95% Wilson) against mean reasoning per control step, one labelled point per
    evaluation that reports reasoning; None when fewer than two do."""
    points, unit = [], "iterations"
    for label, info in evals:
        ava = reasoning_report(info)
        ok = [bool(v) for res in task_metrics(info).values() for v in res.get("successes", [])]
        if ava is None or not ok:
            continue
        summary = success_summary(ok)
        points.append((label, float(ava["mean_reasoning_steps"]), summary["pc_success"], *summary["pc_success_ci95"]))
        unit = ava.get("reasoning_unit", unit)
    if len(points) < 2:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    points.sort(key=lambda p: p[1])
    xs, ys = [p[1] for p in points], [p[2] for p in points]
    ax.errorbar(
        xs,
        ys,
        yerr=[[y - p[3] for y, p in zip(ys, points)], [p[4] - y for y, p in zip(ys, points)]],
        fmt="o-",
        capsize=3,
        color="tab:blue",
    )
    for i, (label, x, y, *_) in enumerate(points):  # neighbours' labels alternate above and below
        ax.annotate(label, (x, y), textcoords="offset points", xytext=(4, 5 if i % 2 == 0 else -11), fontsize=7)
    ax.margins(x=0.12)  # room for the last point's label
    ax.set_xlabel(f"mean reasoning {unit} per control step")
    ax.set_ylabel("success (%, 95% Wilson)")
    ax.set_title("success against reasoning", fontsize=9)
    fig.tight_layout()
    path = out / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_run(run_dir: str | Path, evals: list[tuple[str, dict]] | None = None) -> list[Path]:
    run_dir = Path(run_dir)
    log = run_dir / "log.jsonl"
    calibration = run_dir / "calibrate" / "calibration.json"
    if not log.is_file() and not evals:
        raise ValueError(f"{run_dir}: no log.jsonl (expected the --out folder of `avavla train`)")
    plt = pyplot()
    out = run_dir / "plots"
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_curves(plt, stage, rows, out) for stage, rows in read_log(log).items()] if log.is_file() else []
    if calibration.is_file():
        paths.append(plot_calibration(plt, json.loads(calibration.read_text()), out))
    if evals:
        paths.append(plot_success(plt, evals, out))
        frontier = plot_frontier(plt, evals, out)
        if frontier:
            paths.append(frontier)
    return paths


def _read_eval(spec: str) -> tuple[str, dict]:
    label, sep, folders = spec.partition("=")
    dirs = [d for d in folders.split("+") if d]
    if not sep or not label or not dirs or not all((Path(d) / "eval_info.json").is_file() for d in dirs):
        raise ValueError(f"--evals {spec!r}: expected LABEL=DIR[+DIR...] with DIR/eval_info.json in each")
    if len(dirs) == 1:
        return label, json.loads((Path(dirs[0]) / "eval_info.json").read_text())
    return label, join_evals(label, [load_run(d) for d in dirs])


def join_evals(label: str, runs: list[Run]) -> dict:
    """One eval_info (the dict form) pooling evaluations of disjoint episode seeds: episodes per task
    concatenated, reasoning per control step weighted by each evaluation's control steps (compare's rule)."""
    episodes: dict[tuple[str, int], int] = {}
    for run in runs:
        if episodes.keys() & run.episodes.keys():
            raise ValueError(
                f"--evals {label!r}: the folders joined with '+' repeat episode seeds ({run.path}); "
                "join evaluations of other episode seeds (e.g. --seed 0 and --seed 1)"
            )
        episodes |= run.episodes
    per_task: dict[str, dict] = {}
    for (task, seed), ok in episodes.items():
        into = per_task.setdefault(task, {"successes": [], "seeds": []})
        into["successes"].append(bool(ok))
        into["seeds"].append(seed)
    for res in per_task.values():
        res["pc_success"] = success_summary(res["successes"])["pc_success"]
    joined: dict = {"per_task": per_task}
    steps = mean_reasoning(runs)
    if steps is not None:
        told = [r.reasoning or {} for r in runs]
        joined["ava"] = {
            "mean_reasoning_steps": steps,
            "control_steps": sum(control_steps(a) for a in told),
            "reasoning_unit": told[0].get("reasoning_unit", "iterations"),
        }
    return joined


def cli_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="avavla plot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", help="an `avavla train --out` folder (plots go to RUN_DIR/plots)")
    p.add_argument(
        "--evals",
        nargs="*",
        default=[],
        metavar="LABEL=DIR",
        help="eval folders to plot per task (+ pools folders of other episode seeds)",
    )
    args = p.parse_args(argv)
    try:
        paths = plot_run(args.run_dir, [_read_eval(s) for s in args.evals])
    except ValueError as exc:
        print(f"avavla plot: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(f"wrote {path}")
    print(f"reproduce: avavla plot {shlex.join(argv)}", file=sys.stderr)
    return 0
