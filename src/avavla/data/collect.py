"""`avavla collect`: scripted-expert demonstrations of a Meta-World suite as a LeRobot v3 dataset.

    avavla collect --suite mt10 --episodes-per-task 50 --out data/mt10 --workers 2

Work is split into episode slots (task, k). A worker tries seeds for its slot until the expert
succeeds (at most --max-attempts), writes the episode as a shard under `<out>.partial/`, and
failed attempts are counted. Killed runs leave only `<out>.partial/`, never a folder at `<out>`;
rerunning the same command keeps the finished shards and does the rest, a different command
starts over. Workers are spawned, not forked: fork hangs inside OSMesa (docs/architecture.md,
"Machine facts").
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from tqdm import tqdm

from avavla.data.features import metaworld_features
from avavla.data.writer import atomic_write_text, finalize, write_shard

FPS = 80  # metaworld: frame_skip 5 x timestep 0.0025 s; MetaWorldEnv.metadata["render_fps"]


@dataclass
class CollectConfig:
    """What `avavla collect` records; everything but `out`, `workers`, `overwrite` and `progress` keys a resume."""

    suite: str = "mt10"  # suite, difficulty group, task, or comma list (avavla.envs.resolve_suite)
    episodes_per_task: int = 50  # successful demonstrations kept per task (the MT50 protocol uses 50)
    out: str = "data/mt10"  # dataset folder to create
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)  # worker processes; 0 = this process
    image_size: int = 64  # square camera image side in pixels
    cameras: tuple[str, ...] = ("corner2", "behindGripper")  # recorded as observation.images.<cam> (AVAConfig's)
    seed: int = 0  # run seed; env seeds are derived from it, the slot and the attempt (expert.collection_seed)
    max_attempts: int = 3  # seeds tried per slot before the slot is given up and counted missing
    max_steps: int = 500  # expert steps before an attempt counts as failed
    # expert steps recorded after the first success: demos that end at success (the default, 0) never
    # show the policy how to close the last centimetres and stay there
    hold_steps: int = 0
    # DART: Gaussian noise (std, in the env's [-1, 1] action units) added to the executed action while
    # the recorded label stays the expert's; the demos then show how to get back onto the path
    action_noise: float = 0.0
    overwrite: bool = False  # replace an existing complete dataset at `out`
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        from avavla.data.expert import SEEDS_PER_RUN
        from avavla.envs import resolve_suite
        from avavla.envs.rendering import CAMERAS
        from avavla.utils.names import unknown_name_error

        self.cameras = tuple(self.cameras)
        for cam in self.cameras:
            if cam not in CAMERAS:
                raise unknown_name_error("camera", cam, CAMERAS)
        if not self.cameras:
            raise ValueError("cameras must name at least one camera")
        self.tasks = resolve_suite(self.suite)  # validates the name, suggests the nearest
        for name in ("episodes_per_task", "image_size", "max_attempts", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.workers < 0 or self.seed < 0 or self.hold_steps < 0:
            raise ValueError(f"workers={self.workers}, seed={self.seed} and hold_steps={self.hold_steps} must be >= 0")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(f"action_noise={self.action_noise} must be in [0, 1] (std in [-1, 1] action units)")
        if self.episodes_per_task * self.max_attempts > SEEDS_PER_RUN:
            raise ValueError(
                f"episodes_per_task={self.episodes_per_task} x max_attempts={self.max_attempts} > {SEEDS_PER_RUN} "
                "seeds per run: slots would reuse seeds of the next --seed"
            )

    def resume_key(self) -> dict:
        """The settings a partial run must share to be resumed."""
        skip = {"out", "workers", "overwrite", "progress"}
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip} | {
            "cameras": list(self.cameras)
        }


@dataclass(frozen=True)
class Slot:
    """One episode to collect: the k-th demonstration of a task."""

    task: str
    index: int

    def stem(self, work: Path) -> Path:
        return work / "shards" / self.task / f"ep-{self.index:04d}"

    def done(self, work: Path) -> bool:
        stem = self.stem(work)
        return stem.with_suffix(".json").exists() or stem.with_suffix(".failed.json").exists()


# ---- worker side ------------------------------------------------------------------------------

_WORKER: dict = {}  # per-process env, built on first use and rebuilt only on task change


def _env_for(task: str, cfg: CollectConfig):
    from avavla.data.expert import make_expert
    from avavla.envs import EnvConfig, make_env

    env_key = (cfg.image_size, cfg.cameras, cfg.max_steps, cfg.hold_steps)
    if _WORKER.get("env_key") != env_key:  # in-process runs may change settings between collect() calls
        if "env" in _WORKER:
            _WORKER.pop("env").close()
        _WORKER.clear()
        env_cfg = EnvConfig(
            task=task,
            image_size=cfg.image_size,
            cameras=cfg.cameras,
            max_steps=cfg.max_steps,
            terminate_on_success=cfg.hold_steps == 0,
        )
        _WORKER.update(env=make_env(env_cfg), env_key=env_key)
    env = _WORKER["env"]
    if _WORKER.get("task") != task:
        env.unwrapped.set_task(task)
        _WORKER["task"], _WORKER["expert"] = task, make_expert(task)
    return env, _WORKER["expert"]


def run_slot(slot: Slot, cfg: CollectConfig, work: Path) -> dict:
    """Collect one slot (retrying seeds) and write its shard or its failure record."""
    from avavla.data.expert import collection_seed, run_expert_episode

    t0 = time.perf_counter()
    env, expert = _env_for(slot.task, cfg)
    frames, failed = 0, []
    for attempt in range(cfg.max_attempts):
        seed = collection_seed(cfg.seed, slot.index, attempt, cfg.max_attempts)
        episode, success = run_expert_episode(env, expert, seed, cfg.max_steps, cfg.hold_steps, cfg.action_noise)
        frames += episode.length
        if success:
            episode.meta.update(attempts=attempt + 1, failed_seeds=json.dumps(failed))
            write_shard(slot.stem(work), episode, metaworld_features(cfg.cameras, cfg.image_size))
            break
        failed.append(seed)
    else:
        atomic_write_text(slot.stem(work).with_suffix(".failed.json"), json.dumps({"failed_seeds": failed}))
    return {
        "task": slot.task,
        "kept": len(failed) < cfg.max_attempts,
        "failed": len(failed),
        "frames": frames,
        "seconds": time.perf_counter() - t0,
    }


def _run_slot_star(args) -> dict:
    return run_slot(*args)


# ---- orchestration ----------------------------------------------------------------------------

WORK_MARKER = ".avavla-collect"  # in each <out>.partial this command made, holding its resume key


def prepare_workdir(cfg: CollectConfig) -> Path | None:
    """The `<out>.partial` folder to work in (kept if resumable), or None if `out` is already done.

    Only what this command made is reused or deleted: a `<out>.partial` without the marker file is
    refused untouched, and no user-given name is used as a glob pattern (a "[" or "*" in --out matched
    other folders).
    """
    out = Path(cfg.out)
    work = out.with_name(out.name + ".partial")
    if work.exists() and not (work / WORK_MARKER).is_file():
        raise FileExistsError(
            f"{work} exists but was not made by avavla collect (no {WORK_MARKER} file in it); "
            f"nothing was deleted: move it away or pick another --out"
        )
    if work.exists():
        _remove_stale_finalize(out)
    if out.exists():
        if not (out / "meta" / "info.json").is_file():
            raise FileExistsError(
                f"{out} exists but is not a dataset (no meta/info.json); remove it or pick another --out"
            )
        if not cfg.overwrite:
            differ = dataset_differences(out, cfg)
            if differ:
                raise ValueError(
                    f"{out} holds a dataset made with other settings: {'; '.join(differ)}. "
                    f"Use --overwrite to replace it, or another --out"
                )
            return None
        shutil.rmtree(out)
    if work.exists() and _read_resume_key(work) != cfg.resume_key():
        print(f"{work}: left by a run with other settings; starting over")
        shutil.rmtree(work)
    if not work.exists():
        _make_workdir(work, cfg.resume_key())
    for partial in work.glob("shards/*/*.partial*"):  # files a killed worker was writing
        partial.unlink()
    return work


def dataset_differences(out: Path, cfg: CollectConfig) -> list[str]:
    """How the complete dataset at `out` differs from what `cfg` asks for; empty when it is that dataset.
    Extra cameras in it are no difference: training reads the cameras its config names."""
    from avavla.data.dataset import image_hw
    from avavla.data.features import camera_of, is_image

    info = json.loads((out / "meta" / "info.json").read_text())
    made = info.get("collection", {}).get("config", {})
    images = {camera_of(k): f for k, f in info.get("features", {}).items() if is_image(f)}
    differ = []
    if made.get("tasks") is not None and list(made["tasks"]) != list(cfg.tasks):
        differ.append(
            f"suite {made.get('suite')!r} ({len(made['tasks'])} tasks) there, {cfg.suite!r} "
            f"({len(cfg.tasks)} tasks) asked"
        )
    missing = [c for c in cfg.cameras if c not in images]
    if missing:
        differ.append(f"cameras {sorted(images)} there, {missing} asked are not")
    sizes = sorted({image_hw(images[c])[0] for c in cfg.cameras if c in images})
    if sizes and sizes != [cfg.image_size]:
        differ.append(f"image size {sizes[0] if len(sizes) == 1 else sizes} there, {cfg.image_size} asked")
    if made.get("episodes_per_task", cfg.episodes_per_task) != cfg.episodes_per_task:
        differ.append(f"{made['episodes_per_task']} episodes per task there, {cfg.episodes_per_task} asked")
    # datasets made before these options ended at success and ran the expert's clean actions
    for name, before in (("hold_steps", 0), ("action_noise", 0.0)):
        if made.get(name, before) != getattr(cfg, name):
            differ.append(f"{name} {made.get(name, before)} there, {getattr(cfg, name)} asked")
    return differ


def _read_resume_key(work: Path) -> dict | None:
    try:
        return json.loads((work / WORK_MARKER).read_text())
    except ValueError:
        return None  # unreadable: treated as other settings (the folder is still ours)


def _make_workdir(work: Path, key: dict) -> None:
    """Created with its marker in one rename, so a kill never leaves an unmarked folder of ours behind."""
    work.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=work.parent, prefix=f".{work.name}.new-"))
    atomic_write_text(tmp / WORK_MARKER, json.dumps(key, indent=2))
    os.replace(tmp, work)


def _remove_stale_finalize(out: Path) -> None:
    """writer.finalize's `<out>.tmp-<8 hex>` folder, left when a kill fell before its rename."""
    stale = re.compile(re.escape(out.name) + r"\.tmp-[0-9a-f]{8}")
    for path in out.parent.iterdir():
        if stale.fullmatch(path.name) and path.is_dir():
            shutil.rmtree(path)


def _run_pending(pending: list[Slot], cfg: CollectConfig, work: Path) -> list[dict]:
    jobs = [(s, cfg, work) for s in pending]
    bar = tqdm(total=len(jobs), desc="collect", unit="ep", disable=not cfg.progress)
    results: list[dict] = []

    def track(result: dict) -> None:
        results.append(result)
        bar.update(1)
        bar.set_postfix(task=result["task"], failed=sum(r["failed"] for r in results))

    if cfg.workers == 0 or len(jobs) <= 1:
        for job in jobs:
            track(_run_slot_star(job))
    else:
        ctx = mp.get_context("spawn")
        # Slots are task-major, so a chunk mostly stays on one task and workers rarely rebuild models.
        chunk = max(1, min(4, len(jobs) // (4 * cfg.workers)))
        with ctx.Pool(min(cfg.workers, len(jobs))) as pool:
            for result in pool.imap_unordered(_run_slot_star, jobs, chunksize=chunk):
                track(result)
    bar.close()
    return results


def collection_report(cfg: CollectConfig, work: Path, results: list[dict], seconds: float) -> dict:
    """The counts kept in info.json under "collection" (failures include earlier, resumed runs)."""
    failed_attempts, missing = {}, {}
    for task in cfg.tasks:
        n_failed = 0
        for marker in (work / "shards" / task).glob("*.json"):
            record = json.loads(marker.read_text())
            seeds = record.get("failed_seeds", record.get("meta", {}).get("failed_seeds", "[]"))
            n_failed += len(json.loads(seeds) if isinstance(seeds, str) else seeds)
            missing[task] = missing.get(task, 0) + marker.name.endswith(".failed.json")
        failed_attempts[task] = n_failed
    frames = sum(r["frames"] for r in results)
    return {
        "config": cfg.resume_key() | {"tasks": cfg.tasks},
        "failed_attempts": failed_attempts,
        "total_failed_attempts": sum(failed_attempts.values()),
        "missing_episodes": {t: n for t, n in missing.items() if n},
        "this_run": {
            "episodes_attempted": len(results),
            "frames_simulated": frames,
            "seconds": round(seconds, 1),
            "workers": cfg.workers,
        },
    }


def collect(cfg: CollectConfig) -> Path:
    """Run (or resume) a collection and write the dataset at `cfg.out`; returns its path."""
    out = Path(cfg.out)
    work = prepare_workdir(cfg)
    if work is None:
        print(f"{out}: complete dataset already there (use --overwrite to recollect)")
        return out
    slots = [Slot(t, k) for t in cfg.tasks for k in range(cfg.episodes_per_task)]
    pending = [s for s in slots if not s.done(work)]
    if len(pending) < len(slots):
        print(f"resuming: {len(slots) - len(pending)} of {len(slots)} episodes already collected in {work}")
    t0 = time.perf_counter()
    results = _run_pending(pending, cfg, work)
    seconds = time.perf_counter() - t0
    report = collection_report(cfg, work, results, seconds)
    markers = [s.stem(work).with_suffix(".json") for s in slots if s.stem(work).with_suffix(".json").exists()]
    finalize(
        markers,
        out,
        metaworld_features(cfg.cameras, cfg.image_size),
        FPS,
        extra_info={"robot_type": "sawyer", "collection": report},
    )
    shutil.rmtree(work)
    _print_summary(out, len(markers), report)
    return out


def _print_summary(out: Path, n_episodes: int, report: dict) -> None:
    run = report["this_run"]
    per_ep = run["seconds"] / max(run["episodes_attempted"], 1)
    print(
        f"wrote {out}: {n_episodes} episodes; failed expert attempts dropped: {report['total_failed_attempts']} "
        f"{ {t: n for t, n in report['failed_attempts'].items() if n} }"
    )
    if report["missing_episodes"]:
        print(f"slots given up after all attempts: {report['missing_episodes']}")
    print(
        f"this run: {run['episodes_attempted']} episodes, {run['frames_simulated']} frames in {run['seconds']} s "
        f"({per_ep:.2f} s/episode with {run['workers']} workers)"
    )


# ---- command line -----------------------------------------------------------------------------


def parse_args(argv: list[str]) -> CollectConfig:
    defaults = CollectConfig.__dataclass_fields__
    p = argparse.ArgumentParser(prog="avavla collect", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--config",
        help="a training config (configs/mt10.json): its suite, data.root, cameras, image size and "
        "data.action_noise are the defaults of --suite, --out, --cameras, --image-size, --action-noise",
    )
    p.add_argument("--suite", help=f"suite, group, task or comma list (default {defaults['suite'].default})")
    p.add_argument("--episodes-per-task", type=int, default=defaults["episodes_per_task"].default)
    p.add_argument("--out", help="dataset folder to create (required without --config)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (0 = in-process)")
    p.add_argument("--image-size", type=int, help=f"default {defaults['image_size'].default}")
    p.add_argument("--cameras", help="comma-separated camera names (default corner2,behindGripper)")
    p.add_argument("--seed", type=int, default=defaults["seed"].default)
    p.add_argument("--max-attempts", type=int, default=defaults["max_attempts"].default)
    p.add_argument("--max-steps", type=int, default=defaults["max_steps"].default)
    p.add_argument(
        "--hold-steps",
        type=int,
        default=defaults["hold_steps"].default,
        help="expert steps recorded after the first success (default 0: demos end at success)",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        help="DART: std of Gaussian noise on the executed expert action; frames keep the clean label "
        f"(default {defaults['action_noise'].default})",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a complete dataset at --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    base = {
        "suite": defaults["suite"].default,
        "out": None,
        "cameras": ",".join(defaults["cameras"].default),
        "image_size": defaults["image_size"].default,
        "action_noise": defaults["action_noise"].default,
    }
    if a.config:
        from avavla.training.config import TrainConfig

        train = TrainConfig.load(a.config)
        base = {
            "suite": train.suite,
            "out": train.data.root,
            "cameras": ",".join(train.model.cameras),
            "image_size": train.model.image_size,
            "action_noise": train.data.action_noise,
        }
    given = {k: getattr(a, k) for k in base if getattr(a, k) is not None}
    v = base | given
    if v["out"] is None:
        p.error("--out is required (or --config, whose data.root it takes)")
    return CollectConfig(
        suite=v["suite"],
        episodes_per_task=a.episodes_per_task,
        out=v["out"],
        workers=a.workers,
        image_size=v["image_size"],
        cameras=tuple(c for c in v["cameras"].split(",") if c),
        seed=a.seed,
        max_attempts=a.max_attempts,
        max_steps=a.max_steps,
        hold_steps=a.hold_steps,
        action_noise=v["action_noise"],
        overwrite=a.overwrite,
        progress=not a.no_progress,
    )


def cli_main(argv: list[str]) -> int:
    try:
        collect(parse_args(argv))
    except (ValueError, FileExistsError) as e:  # bad settings, or an --out that holds something else
        raise SystemExit(f"avavla collect: {e}") from None
    return 0


if __name__ == "__main__":  # spawned workers re-import this module; keep the entry guarded
    import sys

    sys.exit(cli_main(sys.argv[1:]))
