"""`avavla curve`: closed-loop success and reasoning iterations of a Stage 3 run against env steps.

The points are the policy Stage 3 started from (RUN/warmup/policy: 0 env steps), the snapshots that
`--set ppo.snapshot_every=N` kept (RUN/ppo_snapshots/iter_NNNN) and the stage's own policy
(RUN/ppo/policy). Each is evaluated on the same episodes (every --seeds evaluation set), so the
points pair with each other; an evaluation already in OUT with the same settings (a killed run's) is kept, not redone.
Writes OUT/curve.json, OUT/curve.csv and, with matplotlib (avavla[plot]), OUT/curve.png.

  avavla train ... --stage ppo --set ppo.snapshot_every=2
  avavla curve runs/s0 --suite peg-insert-side-v3 --episodes-per-task 50 --seeds 0,1 --fixed-depth 6
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from avavla.evaluation.compare import Run, load_run, mean_reasoning, paired_arrays, paired_diff
from avavla.evaluation.schema import wilson
from avavla.utils.io import atomic_write_bytes, atomic_write_text


@dataclass
class Point:
    """One policy on the curve: where it lies (iteration, env steps) and where it is saved."""

    iteration: int
    env_steps: int
    policy: Path


def curve_points(run_dir: Path, stage: str = "ppo", start: str | None = "warmup") -> list[Point]:
    """The start stage's policy (0 env steps), the stage's snapshots and its own policy, in training order.

    A finished stage's policy is its last point (snapshots at or past its step are not this run's); an
    unfinished stage's checkpoint is a point where no snapshot holds the same iteration."""
    from avavla.training.run import SNAPSHOT_JSON, STATE_JSON, snapshot_root

    points = []
    if start:
        if not (run_dir / start / "policy").is_dir():
            raise ValueError(
                f"{run_dir}: no {start}/policy to start the curve from (--start names the stage {stage} "
                f"started from; --start '' draws from the first snapshot)"
            )
        points.append(Point(0, 0, run_dir / start / "policy"))
    snapshots = []
    root = snapshot_root(run_dir, stage)
    for folder in root.glob("iter_*") if root.is_dir() else []:
        meta_path = folder / SNAPSHOT_JSON
        if not meta_path.is_file():
            continue  # not one StageRun.snapshot wrote (those appear whole or not at all)
        meta = _read_json(meta_path, ("iteration", "env_steps"))
        snapshots.append(Point(int(meta["iteration"]), int(meta["env_steps"]), folder / "policy"))
    state = run_dir / stage / STATE_JSON
    if state.is_file() and (run_dir / stage / "policy").is_dir():
        told = _read_json(state, ("step",))
        step = int(told["step"])
        steps = int((told.get("metrics") or {}).get("charts/env_steps", 0))
        if told.get("done"):
            snapshots = [p for p in snapshots if p.iteration < step]
        if told.get("done") or all(p.iteration != step for p in snapshots):
            snapshots.append(Point(step, steps, run_dir / stage / "policy"))
    points += sorted(snapshots, key=lambda p: p.iteration)
    if not any(p.iteration for p in points):
        raise ValueError(
            f"{run_dir}: no {stage} policy or snapshot to draw (expected the --out folder of `avavla train` "
            f"with a {stage} stage; `--set ppo.snapshot_every=N` keeps the points between its start and end)"
        )
    return points


def _read_json(path: Path, keys: tuple[str, ...]) -> dict:
    """A JSON object with these keys, or a ValueError that names the file."""
    try:
        told = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(told, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(told).__name__}")
    missing = [k for k in keys if k not in told]
    if missing:
        raise ValueError(f"{path}: expected the keys {', '.join(keys)}; {', '.join(missing)} missing")
    return told


def weights_stamp(policy: Path) -> list:
    """(name, size, mtime_ns) of a policy folder's files: the same path can hold new weights.

    Not a content hash: safetensors writes its metadata in a varying order, so the bytes of one saved
    policy differ between saves. A re-save of the same weights therefore reruns its points too."""
    stats = sorted((str(f.relative_to(policy)), f.stat()) for f in policy.rglob("*") if f.is_file())
    return [[name, st.st_size, st.st_mtime_ns] for name, st in stats]


POINT_JSON = "point.json"  # what an evaluation folder of the curve was run with


def point_settings(point: Point, args: argparse.Namespace, seed: int, stamp: list) -> dict:
    return {
        "policy": str(point.policy.resolve()),
        "weights": stamp,
        "suite": args.suite,
        "episodes_per_task": args.episodes_per_task,
        "seed": seed,
        "fixed_depth": args.fixed_depth,
        "tau": args.tau,
        "max_steps": args.max_steps,
    }


def evaluated(folder: Path, settings: dict) -> bool:
    """True when folder holds a finished evaluation run with these settings (a killed curve's, say)."""
    marker = folder / POINT_JSON
    if not (folder / "eval_info.json").is_file() or not marker.is_file():
        return False
    try:
        return json.loads(marker.read_text()) == settings
    except json.JSONDecodeError:
        return False


def evaluate_point(point: Point, args: argparse.Namespace, seed: int, out: Path) -> None:
    """`avavla eval` of one point on one evaluation set, written to out/eval_info.json."""
    from avavla.envs.libero.suites import is_libero_suite
    from avavla.evaluation.cli import env_overrides, load_policy, make_env_config, set_budgets
    from avavla.evaluation.evaluate import evaluate

    libero = is_libero_suite(args.suite)
    policy = load_policy(str(point.policy), libero)
    budget = argparse.Namespace(
        policy=str(point.policy), fixed_depth=args.fixed_depth, tau=args.tau, truncate_tokens=None, truncate_ms=None
    )
    set_budgets(policy, budget)
    looks = argparse.Namespace(image_size=None, cameras=None)
    env_cfg = make_env_config(libero, (), env_overrides(policy, looks, libero))
    evaluate(
        policy,
        args.suite,
        args.episodes_per_task,
        seed=seed,
        n_envs=args.n_envs,
        max_steps=args.max_steps,
        out_dir=out,
        async_=not args.sync,
        env_cfg=env_cfg,
        progress=not args.no_progress,
    )


def summarise(points: list[Point], runs: list[list[Run]]) -> list[dict]:
    """One row per point: success with its Wilson interval, the paired difference to the first point, reasoning."""
    rows = []
    for i, (point, sets) in enumerate(zip(points, runs)):
        ok = [v for r in sets for v in r.episodes.values()]
        lo, hi = wilson(sum(ok), len(ok))
        row = {
            "iteration": point.iteration,
            "env_steps": point.env_steps,
            "policy": str(point.policy),
            "episodes": len(ok),
            "successes": int(sum(ok)),
            "success_rate": 100.0 * sum(ok) / len(ok),
            "ci95_low": lo,
            "ci95_high": hi,
            "vs_start": None,
            "vs_start_ci95": None,
            "mean_reasoning_iterations": mean_reasoning(sets),
        }
        if i:
            d, dlo, dhi = paired_diff(*paired_arrays(runs[0], sets))
            row["vs_start"], row["vs_start_ci95"] = d, [dlo, dhi]
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    lines = [
        "| iteration | env steps | episodes | success (95% Wilson) | vs start (paired 95%) | reasoning iterations |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        diff = "-"
        if r["vs_start"] is not None:
            lo, hi = r["vs_start_ci95"]
            diff = f"{r['vs_start']:+.1f} ({lo:+.1f} to {hi:+.1f})"
        steps = "-" if r["mean_reasoning_iterations"] is None else f"{r['mean_reasoning_iterations']:.2f}"
        lines.append(
            f"| {r['iteration']} | {r['env_steps']:,} | {r['episodes']} | {r['success_rate']:.1f} "
            f"({r['ci95_low']:.1f}-{r['ci95_high']:.1f}) | {diff} | {steps} |"
        )
    return "\n".join(lines)


def to_csv(rows: list[dict]) -> str:
    keys = [k for k in rows[0] if k != "vs_start_ci95"] + ["vs_start_ci95_low", "vs_start_ci95_high"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        ci = r["vs_start_ci95"] or [None, None]
        flat = {k: v for k, v in r.items() if k != "vs_start_ci95"}
        writer.writerow({**flat, "vs_start_ci95_low": ci[0], "vs_start_ci95_high": ci[1]})
    return buf.getvalue()


def plot_curve(rows: list[dict], out: Path, title: str) -> Path | None:
    """success (with its Wilson band) and reasoning iterations against env steps; None without matplotlib."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [r["env_steps"] for r in rows]
    fig, (ax_s, ax_k) = plt.subplots(1, 2, figsize=(9, 3.2))
    ax_s.fill_between(xs, [r["ci95_low"] for r in rows], [r["ci95_high"] for r in rows], alpha=0.25)
    ax_s.plot(xs, [r["success_rate"] for r in rows], marker="o")
    ax_s.set(xlabel="env steps", ylabel="success (%), 95% Wilson", ylim=(0, 100))
    steps = [r["mean_reasoning_iterations"] for r in rows]
    if all(s is not None for s in steps):
        ax_k.plot(xs, steps, marker="o")
    ax_k.set(xlabel="env steps", ylabel="reasoning iterations / control step", ylim=(0, None))
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path, buf = out / "curve.png", io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="avavla curve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", help="an `avavla train --out` folder with a Stage 3 (ppo) stage")
    p.add_argument("--suite", default="mt10", help="what `avavla eval --suite` takes")
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--seeds", default="0", help="comma-separated evaluation seeds (sets); each point runs every one")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--fixed-depth", type=int, help="run exactly this many reasoning iterations (no exit gate)")
    budget.add_argument(
        "--tau", type=float, help="exit threshold (default: each policy's own, the config's before Stage 4 calibrates)"
    )
    p.add_argument("--stage", default="ppo", choices=["ppo"], help="the stage whose snapshots to draw")
    p.add_argument("--start", default="warmup", help="the stage it started from (its policy is the 0-step point)")
    p.add_argument("--n-envs", type=int, default=2, help="parallel env worker processes")
    p.add_argument("--max-steps", type=int, help="episode limit; default 500 on Meta-World, the suite's on LIBERO")
    p.add_argument("--sync", action="store_true", help="run envs in-process (SyncVectorEnv)")
    p.add_argument("--out", help="default RUN_DIR/curve")
    p.add_argument("--no-progress", action="store_true")
    return p


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds {text!r}: expected distinct comma-separated integers >= 0, e.g. 0,1")
    return seeds


def cli_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    run_dir = Path(args.run_dir)
    out = Path(args.out) if args.out else run_dir / "curve"
    try:
        seeds = parse_seeds(args.seeds)
        if args.episodes_per_task < 1:
            raise ValueError(f"--episodes-per-task {args.episodes_per_task}: expected >= 1")
        points = curve_points(run_dir, args.stage, args.start)
        runs = []
        for point in points:
            sets, stamp = [], weights_stamp(point.policy)
            for seed in seeds:
                folder = out / f"iter_{point.iteration:04d}" / f"set{seed}"
                settings = point_settings(point, args, seed, stamp)
                if not evaluated(folder, settings):
                    print(f"curve: iteration {point.iteration} ({point.policy}), set {seed}", file=sys.stderr)
                    (folder / POINT_JSON).unlink(missing_ok=True)  # the old marker must not vouch for new results
                    evaluate_point(point, args, seed, folder)
                    atomic_write_text(folder / POINT_JSON, json.dumps(settings, indent=2) + "\n")
                sets.append(load_run(folder))
            runs.append(sets)
        rows = summarise(points, runs)
    except (ValueError, OSError) as exc:
        raise SystemExit(f"avavla curve: {exc}") from None
    command = "avavla curve " + shlex.join(argv)
    atomic_write_text(out / "curve.json", json.dumps({"command": command, "points": rows}, indent=2) + "\n")
    atomic_write_text(out / "curve.csv", to_csv(rows))
    print(markdown(rows))
    figure = plot_curve(rows, out, f"{args.stage} ({run_dir.resolve().name}), {args.suite}")
    plotted = ", curve.png" if figure else " (no plot: pip install 'avavla[plot]')"
    print(f"wrote {out}/curve.json, curve.csv{plotted}")
    print(f"reproduce: {command}", file=sys.stderr)
    return 0
