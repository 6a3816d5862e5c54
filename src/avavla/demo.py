"""`avavla demo` (`make demo`): the whole method end to end on a few Meta-World tasks.

Collect expert demonstrations -> Stage 1 BC -> Stage 2 latent warmup -> Stage 3 joint PPO ->
Stage 4 exit-gate calibration -> evaluate the BC-only policy and the full model on held-out
seeds -> a short table (success per task, mean reasoning iterations, latency), also written to
the report folder. Every step resumes: rerunning after a kill continues where it stopped.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from avavla.training.config import TrainConfig
from avavla.utils.io import atomic_write_text

# Stage budgets of ~15 minutes on 2 quiet CPU cores: 14 min 43 s measured with two cameras, every task 100% for
# BC and AVA-VLA (2,000 BC steps and 10 PPO iterations took 18 min 19 s; docs/results.md has the stage times).
DEMO_SETS = {
    "bc.steps": 1500,
    "bc.ckpt_every": 250,
    "warmup.steps": 300,
    "warmup.ckpt_every": 150,
    "ppo.iterations": 8,
    "ppo.n_envs": 4,
    "ppo.rollout_steps": 64,
    "ppo.minibatch_size": 64,
    "ppo.max_episode_steps": 200,
    "calibrate.steps": 300,
    "calibrate.max_batches": 10,
    "data.val_fraction": 0.2,
}
TINY_SETS = {  # a smoke run for tests: every stage for a few steps
    "bc.steps": 4,
    "warmup.steps": 2,
    "ppo.iterations": 1,
    "ppo.n_envs": 1,
    "ppo.rollout_steps": 4,
    "ppo.minibatch_size": 2,
    "ppo.epochs": 1,
    "ppo.max_episode_steps": 8,
    "calibrate.steps": 4,
    "calibrate.max_batches": 2,
    "data.val_fraction": 0.5,
}


# --tiny (issue 13: it used to collect 150 episodes and evaluate 2 x 50 x 300 steps, 13 minutes)
TINY_DEMO = {"tasks": "reach-v3", "episodes_per_task": 3, "eval_episodes": 2, "eval_max_steps": 40}


@dataclass
class DemoConfig:
    tasks: str = "button-press-topdown-v3,drawer-close-v3,handle-press-v3,door-open-v3,window-open-v3"  # suite or list
    episodes_per_task: int = 30  # expert demonstrations per task
    eval_episodes: int = 10  # evaluation episodes per task (held-out seeds)
    eval_max_steps: int = 300  # env steps per evaluation episode
    out: str = "runs/demo"  # data, checkpoints and logs
    report: str = "reports/demo"  # report.md + report.json
    preset: str = "small"  # training preset
    workers: int = 2  # collection worker processes
    sets: dict = field(default_factory=lambda: dict(DEMO_SETS))  # training overrides


def collect_data(cfg: DemoConfig, root: Path, image_size: int, cameras: tuple[str, ...], progress: bool = True) -> Path:
    from avavla.data.collect import CollectConfig, collect

    if (root / "meta" / "info.json").exists():
        return root
    return collect(
        CollectConfig(
            suite=cfg.tasks,
            episodes_per_task=cfg.episodes_per_task,
            out=str(root),
            workers=cfg.workers,
            image_size=image_size,
            cameras=cameras,
            progress=progress,
        )
    )


def evaluate_checkpoint(
    path: Path, cfg: DemoConfig, out: Path, fixed_depth: bool = False, n_videos: int = 0, progress: bool = True
) -> dict:
    """Success per task; fixed_depth runs the depth the policy was trained at (a BC policy has no gate).
    The first `n_videos` episodes (breadth-first over tasks) go to out/videos as 256 px mp4s."""
    from avavla.envs import EnvConfig
    from avavla.evaluation import evaluate, task_metrics
    from avavla.policy import AVAPolicy

    policy = AVAPolicy.from_pretrained(path).eval()
    if fixed_depth:
        depth = policy.config.train_steps
        policy.set_exit(tau=2.0, min_steps=depth, max_steps=depth)
    env_cfg = EnvConfig(image_size=policy.config.image_size, cameras=policy.config.cameras)
    res = evaluate(
        policy,
        cfg.tasks,
        episodes_per_task=cfg.eval_episodes,
        max_steps=cfg.eval_max_steps,
        n_envs=min(2, cfg.eval_episodes),
        out_dir=out,
        env_cfg=env_cfg,
        n_videos=n_videos,
        progress=progress,
    )
    return {
        "per_task": {t: r["pc_success"] for t, r in task_metrics(res).items()},
        "overall": res["overall"]["pc_success"],
        **policy.usage_summary(),
    }


def latency(path: Path) -> dict:
    from avavla.bench.latency import bench_batch1, fresh_cot
    from avavla.policy import AVAPolicy

    policy = AVAPolicy.from_pretrained(path).eval()
    cot, tokens = fresh_cot(policy)  # bench_batch1 times a CoT baseline beside; the demo reports AVA's rows only
    rows = bench_batch1(policy, n=50, warmup=5, adaptive_depth=2, trained_gate=True, cot=cot.eval(), cot_tokens=tokens)[
        "rows"
    ]
    return {
        "adaptive_ms": rows["adaptive"]["mean_ms"],
        "adaptive_steps": rows["adaptive"]["mean_steps"],
        "direct_ms": rows["direct"]["mean_ms"],
        "fixed_10_ms": rows["fixed_10"]["mean_ms"],
    }


def format_table(report: dict) -> str:
    bc, full = report["eval"]["bc"], report["eval"]["full"]
    lines = [f"{'task':<28} {'BC only':>8} {'AVA-VLA':>8}"]
    for task in bc["per_task"]:
        lines.append(f"{task:<28} {bc['per_task'][task]:>7.0f}% {full['per_task'][task]:>7.0f}%")
    lines.append(f"{'mean':<28} {bc['overall']:>7.0f}% {full['overall']:>7.0f}%")
    lat = report["latency"]
    lines.append(
        f"\nmean reasoning iterations per control step: BC {bc['mean_reasoning_iterations']:.2f} "
        f"(fixed), AVA-VLA {full['mean_reasoning_iterations']:.2f} (exit gate, tau={report['tau']:.2f})"
    )
    lines.append(
        f"latency at batch 1: adaptive {lat['adaptive_ms']:.2f} ms ({lat['adaptive_steps']:.2f} iterations), "
        f"depth 1 {lat['direct_ms']:.2f} ms, depth 10 {lat['fixed_10_ms']:.2f} ms"
    )
    lines.append("stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in report["seconds"].items()))
    return "\n".join(lines)


def run_demo(cfg: DemoConfig, progress: bool = True) -> dict:
    from avavla.envs import resolve_suite
    from avavla.policy import AVAPolicy
    from avavla.training.pipeline import train

    out, seconds = Path(cfg.out), {}
    train_cfg = TrainConfig.preset_config(cfg.preset).override(
        {**cfg.sets, "data.root": str(out / "data"), "out_dir": str(out), "suite": cfg.tasks}
    )
    t0 = time.time()
    collect_data(cfg, out / "data", train_cfg.model.image_size, train_cfg.model.cameras, progress)
    seconds["collect"] = time.time() - t0
    for stage in ("bc", "warmup", "ppo", "calibrate"):
        t0 = time.time()
        train(train_cfg, [stage], resume=True, show_progress=progress)
        seconds[stage] = time.time() - t0
    t0 = time.time()
    report = {
        "config": asdict(cfg),
        "seconds": seconds,
        "eval": {
            "bc": evaluate_checkpoint(out / "bc" / "policy", cfg, out / "eval_bc", fixed_depth=True, progress=progress),
            "full": evaluate_checkpoint(
                out / "calibrate" / "policy",
                cfg,
                out / "eval_full",
                n_videos=len(resolve_suite(cfg.tasks)),
                progress=progress,
            ),
        },
        "latency": latency(out / "calibrate" / "policy"),
        "tau": AVAPolicy.from_pretrained(out / "calibrate" / "policy").config.tau,
    }
    seconds["eval"] = time.time() - t0
    return report


EVALS = (("BC only", "eval_bc"), ("AVA-VLA", "eval_full"))  # the demo's evaluations: label, folder in --out


def report_plots(run_dir: Path, folder: Path) -> list[Path] | None:
    """`avavla plot` of the demo run (training curves per stage, the tau sweep, success per task of BC
    beside AVA-VLA), copied into the report folder; None when matplotlib (avavla[plot]) is missing."""
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        return None
    from avavla.evaluation.plot import plot_run

    evals = [
        (label, json.loads((run_dir / sub / "eval_info.json").read_text()))
        for label, sub in EVALS
        if (run_dir / sub / "eval_info.json").is_file()
    ]
    return copy_into(plot_run(run_dir, evals), folder)


def report_videos(source: Path, folder: Path) -> list[Path]:
    """The evaluation's mp4s copied into the report folder (a report that travels keeps its videos)."""
    return copy_into(sorted(source.glob("*.mp4")), folder)


def copy_into(paths: list[Path], folder: Path) -> list[Path]:
    """Copy each file into `folder` under its own name; the copies' paths, in order."""
    folder.mkdir(parents=True, exist_ok=True)
    copies = [folder / path.name for path in paths]
    for path, copy in zip(paths, copies):
        shutil.copyfile(path, copy)
    return copies


def write_report(report: dict, folder: Path, command: str) -> str:
    table = format_table(report)
    plots = report_plots(Path(report["config"]["out"]), folder)
    if plots is None:
        figures = "plots: none (`pip install 'avavla[plot]'` for matplotlib, then rerun: every step resumes)\n"
    else:
        figures = "".join(f"![{p.stem}]({p.name})\n\n" for p in plots)
    videos = report_videos(Path(report["config"]["out"]) / "eval_full" / "videos", folder / "videos")
    films = "".join(f"- [{v.stem}](videos/{v.name})\n" for v in videos) or "none recorded\n"
    atomic_write_text(folder / "report.json", json.dumps(report, indent=2) + "\n")
    text = (
        f"# avavla demo\n\n```\n{table}\n```\n\n## Plots\n\n{figures}"
        f"## Videos (AVA-VLA, first episode of each task, 256 px)\n\n{films}\nreproduce: `{command}`\n"
    )
    atomic_write_text(folder / "report.md", text)
    return table


def cli_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="avavla demo", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", help=f"suite or task list (default {DemoConfig.tasks}; --tiny: {TINY_DEMO['tasks']})")
    ap.add_argument("--episodes-per-task", type=int, help=f"default {DemoConfig.episodes_per_task}")
    ap.add_argument("--eval-episodes", type=int, help=f"default {DemoConfig.eval_episodes}")
    ap.add_argument("--eval-max-steps", type=int, help=f"default {DemoConfig.eval_max_steps}")
    ap.add_argument("--out", default=DemoConfig.out)
    ap.add_argument("--report", default=DemoConfig.report)
    ap.add_argument("--workers", type=int, default=DemoConfig.workers)
    ap.add_argument(
        "--tiny",
        action="store_true",
        help="a smoke run of every step (tiny model, one task, a few episodes and steps; ~1 min on 2 cores)",
    )
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="training override")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    from avavla.training.cli import parse_sets

    sets = dict(TINY_SETS if args.tiny else DEMO_SETS) | parse_sets(args.set)
    sizes = {k: getattr(args, k) for k in TINY_DEMO if getattr(args, k) is not None}
    base = TINY_DEMO if args.tiny else {k: getattr(DemoConfig, k) for k in TINY_DEMO}
    cfg = DemoConfig(
        **(base | sizes),
        out=args.out,
        report=args.report,
        workers=args.workers,
        preset="tiny" if args.tiny else "small",
        sets=sets,
    )
    try:
        report = run_demo(cfg, progress=not args.no_progress)
    except ValueError as e:
        raise SystemExit(f"avavla demo: {e}") from None
    command = "avavla demo " + shlex.join(argv)
    print(write_report(report, Path(cfg.report), command))
    print(f"report: {cfg.report}/report.md\nreproduce: {command}")
    return 0
