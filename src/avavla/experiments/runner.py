"""Runs one experiment: its cells through the cache, then results.json, table.md and plots in its folder.

    <out>/<name>/results.json   every figure under stable keys, with the command, commit, machine, seeds
    <out>/<name>/table.md       the table, our figures beside the paper's
    <out>/<name>/plots/*.png
    <out>/cache/                datasets, checkpoints and cells shared by every experiment (cache.py)

An experiment is a function of a `Context`, which trains (or finds) checkpoints and evaluates rows of
them as cells; rerunning after a kill recomputes only the cells that had not finished.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from avavla.experiments.cache import Cache, Checkpoint, replace_fields
from avavla.experiments.scale import Scale, Suite
from avavla.experiments.variants import RECIPES, Row
from avavla.utils.io import atomic_write_text

RESULTS_JSON, TABLE_MD = "results.json", "table.md"


@dataclass
class Result:
    """What an experiment function returns; the runner adds provenance and writes it."""

    rows: dict  # every figure, under stable keys
    table: str  # markdown
    claims: list[dict] = field(default_factory=list)  # the paper's claims checked here (tables.claim)
    notes: list[str] = field(default_factory=list)  # what a reader must know to read the table
    plots: list[str] = field(default_factory=list)  # PNG paths relative to the experiment folder


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    paper_table: str  # the \\label of the paper's table (Think Less, Act Early) this regenerates
    run: Callable[[Context], Result]


class Context:
    """An experiment's access to data, checkpoints and cells at one scale and set of seeds."""

    def __init__(self, scale: Scale, seeds: tuple[int, ...], folder: Path, cache: Cache, progress: bool = True):
        self.scale, self.seeds, self.folder, self.cache, self.progress = scale, tuple(seeds), folder, cache, progress
        self._data: dict[str, tuple[Path, dict]] = {}
        self._ckpts: dict[tuple, Checkpoint] = {}

    def seeds_of(self, suite: Suite | None = None) -> tuple[int, ...]:
        """The training seeds of `suite`: its own (`--suite-seeds`), else the run's."""
        return (suite or self.scale.suite).seeds or self.seeds

    @property
    def plots(self) -> Path:
        path = self.folder / "plots"
        path.mkdir(parents=True, exist_ok=True)
        return path

    # ------------------------------------------------------------------ training
    def train_config(self, recipe: str, seed: int, suite: Suite | None = None):
        from avavla.training.config import TrainConfig

        suite = suite or self.scale.suite
        r = RECIPES[recipe]
        cfg = TrainConfig.preset_config(self.scale.preset)
        if r.policy != "ava":
            cfg = cfg.with_policy(r.policy)
        cfg = replace_fields(cfg, {**suite.sets, **dict(r.sets), "suite": suite.suite, "seed": seed})
        root, _ = self.dataset(suite, cfg)
        return replace_fields(cfg, {"data.root": str(root)})

    def dataset(self, suite: Suite | None = None, cfg=None) -> tuple[Path, dict]:
        """(root, identity) of the suite's demonstrations: the scale's data_root, else a collection with the
        cameras, image size and DART noise (data.action_noise) of the suite's training config `cfg`."""
        suite = suite or self.scale.suite
        if suite.suite not in self._data:
            if self.scale.data_root and suite is self.scale.suite:
                self._data[suite.suite] = self.cache.given(self.scale.data_root)
            else:
                cfg = cfg or self.train_config("full", self.seeds_of(suite)[0], suite)
                self._data[suite.suite] = self.cache.collected(
                    suite.suite,
                    suite.episodes_per_task,
                    cfg.model.image_size,
                    cfg.model.cameras,
                    self.scale.collect_workers,
                    action_noise=cfg.data.action_noise,
                )
        return self._data[suite.suite]

    def checkpoint(self, recipe: str, seed: int, suite: Suite | None = None) -> Checkpoint:
        suite = suite or self.scale.suite
        if (recipe, seed, suite.suite) not in self._ckpts:
            cfg = self.train_config(recipe, seed, suite)
            r = RECIPES[recipe]
            self._ckpts[recipe, seed, suite.suite] = self.cache.checkpoint(
                cfg, r.stages, self.dataset(suite)[1], r.skip
            )
        return self._ckpts[recipe, seed, suite.suite]

    def load(self, row: Row, seed: int, suite: Suite | None = None):
        """The row's policy with its exit setting applied, in eval mode."""
        from avavla.policy import AVAPolicy

        policy = AVAPolicy.from_pretrained(self.checkpoint(row.recipe, seed, suite).policy).eval()
        row.configure(policy)
        return policy

    # ------------------------------------------------------------------ cells
    def cell(self, kind: str, key: dict, compute: Callable[[Path], dict]) -> dict:
        return self.cache.cell(kind, key, compute)

    def evaluate(
        self, row: Row, seed: int, suite: Suite | None = None, perturbations: tuple = (), n_envs: int | None = None
    ) -> dict:
        """Success of `row` on the suite's held-out episode seeds of `seed` (paired across rows), as a cell."""
        from avavla.experiments.measure import evaluation_cell

        return evaluation_cell(
            self, row, seed, suite or self.scale.suite, tuple(perturbations), n_envs or self.scale.n_envs
        )

    def run_of(self, result: dict):
        """The compare.Run of an evaluation cell: its episodes by (task, episode seed), for pairing."""
        from avavla.evaluation.compare import load_run

        return load_run(self.cache.root / result["cell"])


# ---------------------------------------------------------------------------- provenance
def git_commit() -> str:
    """HEAD of the checkout this package runs from, marked when the tree has uncommitted changes."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return head + (" (with uncommitted changes)" if dirty else "")


def machine() -> dict:
    import torch

    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average": list(os.getloadavg()),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    return info


# ---------------------------------------------------------------------------- running
def run_experiment(
    exp: Experiment,
    scale: Scale,
    seeds: tuple[int, ...],
    out: str | Path,
    cache: Cache | None = None,
    progress: bool = True,
    command: str | None = None,
) -> dict:
    """Run `exp` into <out>/<name>/ and return its results.json content."""
    out = Path(out)
    folder = out / exp.name
    folder.mkdir(parents=True, exist_ok=True)
    cache = cache or Cache(out / "cache", progress=progress)
    started, t0 = datetime.datetime.now().isoformat(timespec="seconds"), time.perf_counter()
    commit = git_commit()  # the code this run imports now, not the checkout's HEAD hours later
    n_before, used_before = len(cache.computed), len(cache.used)
    ctx = Context(scale, seeds, folder, cache, progress)
    result = exp.run(ctx)
    results = {
        "experiment": exp.name,
        "title": exp.title,
        "paper_table": exp.paper_table,
        "scale": scale.name,
        "seeds": list(seeds),
        "suite": scale.suite.suite,
        "suites": [s.suite for s in scale.suites],  # `main` reports each
        "suite_seeds": {s.suite: list(s.seeds) for s in scale.suites if s.seeds},  # where not `seeds`
        "data_root": scale.data_root,  # None: collected into the cache by the scale's settings
        "eval_episodes_per_task": scale.eval_episodes,
        "eval_max_steps": scale.eval_max_steps,
        "command": command
        or f"avavla experiment {exp.name} --scale {scale.name} --seeds {','.join(map(str, seeds))} --out {out}",
        "git_commit": commit,
        "machine": machine(),
        "started": started,
        "seconds": time.perf_counter() - t0,
        "cells_computed": len(cache.computed) - n_before,
        # what the cells cost when they were computed (this run or an earlier one; training not included)
        "cells": len({u["cell"] for u in cache.used[used_before:]}),
        "cell_seconds": sum({u["cell"]: u["seconds"] for u in cache.used[used_before:]}.values()),
        "rows": result.rows,
        "claims": result.claims,
        "notes": result.notes,
        "plots": result.plots,
    }
    atomic_write_text(folder / RESULTS_JSON, json.dumps(results, indent=2, default=_default) + "\n")
    atomic_write_text(folder / TABLE_MD, result.table.rstrip() + "\n")
    return results


def _default(x):
    return x.tolist() if hasattr(x, "tolist") else str(x)


def print_summary(results: dict, file=sys.stdout) -> None:
    print(
        f"\n{results['experiment']}: {results['title']} ({results['scale']} scale, seeds {results['seeds']}, "
        f"{results['seconds']:.0f} s, {results['cells_computed']} cells computed)",
        file=file,
    )
    for claim in results["claims"]:
        print(f"  - {claim['claim']}: {claim['verdict']}", file=file)
