"""What experiments share and never recompute: datasets, trained checkpoints and finished cells.

    <cache>/data/<id>/           a collected dataset, named by the hash of what collection records
    <cache>/ckpt/<key>/          a training run folder (`avavla train --out`) holding every stage up to
                                 the one whose key names it
    <cache>/cells/<kind>/<key>/  one finished measurement: key.json (what it is), its files, and
                                 result.json, written last and atomically: present = done

A checkpoint's key hashes the training config (minus paths, and only the fields that differ from their
defaults: a field added later with a default that keeps the old behaviour keeps the old keys; bump
CACHE_VERSION when a changed default changes what a config trains), the data's identity and the seed, one
stage at a time: the key of stage s covers the config sections of the stages up to s only, so two
recipes that differ from Stage 3 on (full AVA-VLA, w/o smoothness in PPO) share their BC and warmup
checkpoints, whichever experiment trained them first. A new key's folder starts as hard links to the
previous stage's folders (stage folders are replaced, never edited in place, by `StageRun.save`).
A cell's key holds everything its result depends on (the checkpoint key, evaluation settings, seeds),
so identical cells of two experiments are one cell. A killed run leaves no result.json; rerunning the
same command recomputes that cell and skips the finished ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from avavla.training.config import STAGES, TrainConfig
from avavla.training.run import STATE_JSON
from avavla.utils.io import atomic_write_text

RESULT_JSON, KEY_JSON = "result.json", "key.json"
CACHE_VERSION = 2  # in every checkpoint key: bump it when a default changes what a config trains
SKIPPED = "skipped: the previous stage's checkpoint is kept"


def digest(obj) -> str:
    """16 hex digits of the sha256 of obj as canonical JSON."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def replace_fields(obj, values: dict):
    """A copy of a (nested) config dataclass with dotted fields replaced: {"bc.steps": 4, "seed": 1}."""
    nested: dict[str, dict] = {}
    flat = {}
    for key, value in values.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[head] = value
    known = {f.name for f in dataclasses.fields(obj)}
    for name in (*nested, *flat):
        if name not in known:
            from avavla.utils.names import unknown_name_error

            raise unknown_name_error(f"{type(obj).__name__} field", name, known)
    changes = {k: replace_fields(getattr(obj, k), v) for k, v in nested.items()}
    return dataclasses.replace(obj, **changes, **flat)


def _canonical(value) -> str:
    """A value as canonical JSON, so that a tuple and the list it was saved as compare equal."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.dumps(value, sort_keys=True, default=str)


def config_delta(obj, default=None) -> dict:
    """The fields of a config dataclass that differ from `default` (by default its class's defaults), nested
    sections compared with their own field defaults (TrainConfig.warmup with its factory's SupervisedConfig),
    as a JSON-able dict. A section of another type than its default (a CoTConfig model) records its type's
    name and is compared with its class's defaults."""
    if default is None:
        try:
            default = type(obj)()
        except TypeError:  # a class with required fields: every field counts
            default = None
    out: dict = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        base = getattr(default, f.name) if default is not None else dataclasses.MISSING
        if dataclasses.is_dataclass(value):
            if type(base) is type(value):
                sub = config_delta(value, base)
            else:
                sub = {"__type__": type(value).__name__, **config_delta(value)}
            if sub:
                out[f.name] = sub
        elif base is dataclasses.MISSING or _canonical(value) != _canonical(base):
            out[f.name] = json.loads(_canonical(value))
    return out


def stage_keys(cfg: TrainConfig, data_id: dict, stages: tuple[str, ...], skip: tuple[str, ...] = ()) -> list[str]:
    """One key per stage: the config without paths and stage sections, the data identity, and the
    sections of the stages up to this one (a skipped stage counts as skipped)."""
    d = config_delta(cfg)
    d.pop("out_dir", None)
    d["data"] = {k: v for k, v in d.get("data", {}).items() if k not in ("root", "num_workers")}
    chain = {k: v for k, v in d.items() if k not in STAGES} | {"data_identity": data_id, "version": CACHE_VERSION}
    keys = []
    for stage in stages:
        chain[stage] = SKIPPED if stage in skip else d.get(stage, {})
        keys.append(digest(chain))
    return keys


@dataclass
class Checkpoint:
    key: str  # the last stage's key: names the policy in every cell that uses it
    run: Path  # its training run folder
    policy: Path  # <run>/<last stage>/policy

    @property
    def stage(self) -> str:
        return self.policy.parent.name


class Cache:
    """Datasets, checkpoints and cells under `root` (default: the experiments' --out/cache)."""

    def __init__(self, root: str | Path, progress: bool = True, log: Callable[[str], None] | None = None):
        self.root = Path(root)
        self.progress = progress
        self.log = log or _print_now
        self.computed: list[str] = []  # cells computed by this process (the rest were found done)
        self.used: list[dict] = []  # every cell read or computed, in order: {"cell", "seconds"}

    # ------------------------------------------------------------------ data
    def collected(
        self,
        suite: str,
        episodes_per_task: int,
        image_size: int,
        cameras: tuple[str, ...],
        workers: int,
        action_noise: float = 0.0,
    ) -> tuple[Path, dict]:
        """Expert demonstrations of `suite` (collected once; `action_noise`: DART, collect --action-noise),
        and their identity for checkpoint keys."""
        from avavla.data.collect import CollectConfig, collect

        cfg = CollectConfig(
            suite=suite,
            episodes_per_task=episodes_per_task,
            image_size=image_size,
            cameras=tuple(cameras),
            workers=workers,
            action_noise=action_noise,
            progress=self.progress,
            out="",
        )
        identity = {"collect": cfg.resume_key()}
        root = self.root / "data" / digest(identity)
        if not (root / "meta" / "info.json").exists():
            self.log(f"collecting {episodes_per_task} demonstrations per task of {suite} into {root}")
            collect(dataclasses.replace(cfg, out=str(root)))
        return root, identity

    @staticmethod
    def given(root: str | Path) -> tuple[Path, dict]:
        """An existing dataset (`Scale.data_root`), identified by its metadata files."""
        root = Path(root)
        meta = [root / "meta" / name for name in ("info.json", "stats.json")]
        missing = [str(p) for p in meta if not p.is_file()]
        if missing:
            raise ValueError(
                f"{str(root)!r} is not a dataset (a LeRobot-format folder, e.g. from `avavla collect`): "
                f"missing {missing}"
            )
        return root, {"files": {p.name: hashlib.sha256(p.read_bytes()).hexdigest()[:16] for p in meta}}

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(
        self, cfg: TrainConfig, stages: tuple[str, ...], data_id: dict, skip: tuple[str, ...] = ()
    ) -> Checkpoint:
        """Train (or find) `stages` of `cfg`, in pipeline order from "bc"; skipped stages keep the previous
        stage's policy. Returns the last stage's checkpoint."""
        if tuple(stages) != STAGES[: len(stages)] or not stages:
            raise ValueError(f"stages {stages} must run in pipeline order from 'bc': {STAGES}")
        keys = stage_keys(cfg, data_id, stages, skip)
        previous: Path | None = None
        for i, (stage, key) in enumerate(zip(stages, keys)):
            run = self.root / "ckpt" / key
            if not _stage_done(run / stage):
                if previous is not None:
                    _link_stages(previous, run, stages[:i])
                t0 = time.perf_counter()
                if stage in skip:
                    _record_skipped(run, stage, stages[i - 1], cfg.seed)
                else:
                    from avavla.training.pipeline import train

                    train(dataclasses.replace(cfg, out_dir=str(run)), [stage], resume=True, show_progress=self.progress)
                self.log(
                    f"trained {stage} ({'skipped' if stage in skip else f'{time.perf_counter() - t0:.0f} s'}) -> {run}"
                )
            previous = run
        return Checkpoint(keys[-1], previous, previous / stages[-1] / "policy")

    # ------------------------------------------------------------------ cells
    def cell(self, kind: str, key: dict, compute: Callable[[Path], dict]) -> dict:
        """compute(folder) -> result, once per (kind, key); later calls read result.json."""
        folder = self.root / "cells" / kind / digest(key)
        done = folder / RESULT_JSON
        if done.exists():
            result = json.loads(done.read_text())
            self.used.append({"cell": result["cell"], "seconds": result["cell_seconds"]})
            return result
        folder.mkdir(parents=True, exist_ok=True)
        self.log(f"cell {kind} ({describe(key)}) -> {folder}")
        atomic_write_text(folder / KEY_JSON, json.dumps(key, indent=2, default=str) + "\n")
        t0 = time.perf_counter()
        result = {
            **compute(folder),
            "cell": str(folder.relative_to(self.root)),
            "cell_seconds": time.perf_counter() - t0,
        }
        atomic_write_text(done, json.dumps(result, indent=2, default=_json_default) + "\n")
        self.computed.append(str(folder))
        self.used.append({"cell": result["cell"], "seconds": result["cell_seconds"]})
        self.log(f"cell {kind} done in {result['cell_seconds']:.1f} s -> {folder}")
        return json.loads(done.read_text())


def describe(key: dict) -> str:
    """A cell key in one line for logs: its set scalar fields and perturbations, not the checkpoint hash."""
    parts: list[str] = []

    def walk(d: dict) -> None:
        for name, value in d.items():
            if name == "checkpoint" or value is None or value == [] or value == {}:
                continue
            if isinstance(value, dict):
                walk(value)
            elif name == "perturbations":
                parts.append("perturbations=" + ",".join(":".join(map(str, p)) for p in value))
            else:
                parts.append(f"{name}={value}")

    walk(key)
    return " ".join(parts)


def _print_now(msg: str) -> None:
    """The default log: printed at once, so a redirected long run shows where it is (stdout is block-buffered)."""
    print(msg, flush=True)


def _json_default(x):
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def _stage_done(stage_dir: Path) -> bool:
    path = stage_dir / STATE_JSON
    return path.exists() and bool(json.loads(path.read_text()).get("done"))


def _link_stages(src: Path, dst: Path, stages: tuple[str, ...]) -> None:
    """dst gets src's stage folders (hard links) and its top-level files (copies: log.jsonl grows)."""
    dst.mkdir(parents=True, exist_ok=True)
    for stage in stages:
        if not (dst / stage).exists():
            shutil.copytree(src / stage, dst / stage, copy_function=_link_or_copy)
    for path in src.iterdir():
        if path.is_file() and not (dst / path.name).exists():
            shutil.copy2(path, dst / path.name)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed
        shutil.copy2(src, dst)


def _record_skipped(run: Path, stage: str, previous: str, seed: int) -> None:
    """The stage's folder holds the previous stage's policy, done, so later stages start from it."""
    from avavla.policy import AVAPolicy
    from avavla.training.run import JsonlLogger, StageRun

    policy = AVAPolicy.from_pretrained(run / previous / "policy")
    stage_run = StageRun(stage, run, JsonlLogger(run / "log.jsonl", True), seed=seed, show_progress=False)
    stage_run.save(policy, 0, done=True, metrics={"skipped": SKIPPED, "policy_from": previous})
