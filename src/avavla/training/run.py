"""What every training stage shares: distributed setup, logging, resumable checkpoints, progress.

A stage writes to `<out_dir>/<stage>/`: the policy (config.json, model.safetensors, stats.json)
plus `trainer_state.pt` (optimisers, schedulers, step, RNG states) and `trainer_state.json`
(step, done). Every write goes through a temporary folder that is renamed into place, so a kill
at any instant leaves the previous complete checkpoint. `<out_dir>/log.jsonl` has one line per
logged step: {"stage", "step", "time", metrics...}, easy to plot with pandas or jq.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import random
import shutil
import statistics
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from avavla.policy import AVAPolicy
from avavla.utils.extras import require_extra
from avavla.utils.io import (
    atomic_dir,
    atomic_write_text,
    recover_interrupted_swap,
    remove_stale_temps,
    temp_targets,
)

STATE_PT, STATE_JSON = "trainer_state.pt", "trainer_state.json"
SNAPSHOT_JSON = "snapshot.json"


def snapshot_root(run_root: Path, stage: str) -> Path:
    """Where StageRun.snapshot keeps a stage's snapshots: <run>/<stage>_snapshots."""
    return Path(run_root) / f"{stage}_snapshots"


def _snapshot_iteration(folder: Path) -> int | None:
    """The iteration a snapshot folder's snapshot.json names; None if it has none that reads."""
    try:
        return int(json.loads((folder / SNAPSHOT_JSON).read_text())["iteration"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


# ---------------------------------------------------------------------------- distributed
@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """torchrun sets RANK / WORLD_SIZE / LOCAL_RANK; gloo on CPU, nccl on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    d = Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    if device.startswith("cuda"):
        torch.cuda.set_device(d.local_rank)
    return d


def rank_device(device: str, d: Dist) -> str:
    return f"cuda:{d.local_rank}" if device == "cuda" and d.enabled else device


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Every RNG's state as tensors and plain Python values, so torch.load(weights_only=True) reads it back."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    numpy_state = (name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached))
    state = {"python": random.getstate(), "numpy": numpy_state, "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------- logging
class JsonlLogger:
    """Appends metrics to log.jsonl (rank 0 only); TensorBoard / wandb mirror it when asked for."""

    def __init__(self, path: Path, enabled: bool, tensorboard: bool = False, wandb_project: str | None = None):
        self.path, self.enabled = path, enabled
        self.tb = self.wandb = None
        check_mirrors(tensorboard, wandb_project)
        if enabled and tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(path.parent / "tensorboard"))
        if enabled and wandb_project:
            import wandb

            self.wandb = wandb.init(project=wandb_project, dir=str(path.parent))

    def log(self, stage: str, step: int, metrics: dict) -> None:
        if not self.enabled:
            return
        row = {"stage": stage, "step": step, "time": time.time(), **metrics}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in metrics.items():
                if isinstance(v, (int, float)):
                    self.tb.add_scalar(f"{stage}/{k}", v, step)
        if self.wandb is not None:
            self.wandb.log({f"{stage}/{k}": v for k, v in metrics.items()}, step=step)

    def rewind(self, stage: str, step: int | None) -> int:
        """Drop `stage`'s lines after `step` (all of them for None), atomically: a killed run logged
        steps past its last checkpoint, and the resumed run logs them again (issue 10). A line torn
        by the kill is dropped too. Returns how many lines went."""
        if not self.enabled or not self.path.exists():
            return 0
        lines = self.path.read_text().splitlines()
        keep = [ln for ln in lines if _kept(ln, stage, step)]
        if len(keep) < len(lines):
            atomic_write_text(self.path, "".join(ln + "\n" for ln in keep))
        return len(lines) - len(keep)


def check_mirrors(tensorboard: bool, wandb_project: str | None) -> None:
    """--tensorboard / --wandb without their package: a one-line error naming the extra."""
    if tensorboard:
        require_extra(("tensorboard",), "tensorboard", "--tensorboard")
    if wandb_project:
        require_extra(("wandb",), "wandb", "--wandb")


class LossWatch:
    """Flags losses that explode: non-finite, or over `factor` x the running median of their last
    `window` logged values (issue 13: a tiny run's smoothness reading reached 4e6 unnoticed)."""

    def __init__(self, factor: float = 100.0, window: int = 50, min_history: int = 3):
        self.factor, self.window, self.min_history = factor, window, min_history
        self.history: dict[str, deque] = {}  # key -> its last `window` finite values

    @staticmethod
    def watched(key: str) -> bool:
        name = key.rsplit("/", 1)[-1]
        return name.endswith("loss") or name == "smoothness"

    def check(self, metrics: dict) -> dict[str, str]:
        """{key: what happened} for the losses of this row that exploded ("smoothness=4e+06 is 2000x ...")."""
        problems = {}
        for key, value in metrics.items():
            if not self.watched(key) or not isinstance(value, (int, float)) or isinstance(value, bool):
                continue
            seen = self.history.setdefault(key, deque(maxlen=self.window))
            if not math.isfinite(value):
                problems[key] = f"{key}={value}"
                continue
            median = statistics.median(seen) if len(seen) >= self.min_history else 0.0
            if median > 0 and abs(value) > self.factor * median:
                problems[key] = f"{key}={value:.3g} is {abs(value) / median:.0f}x its running median {median:.3g}"
            seen.append(value)
        return problems


def _kept(line: str, stage: str, step: int | None) -> bool:
    try:
        row = json.loads(line)
    except json.JSONDecodeError:
        return False
    if not isinstance(row, dict):
        return False
    return row.get("stage") != stage or (step is not None and row.get("step", 0) <= step)


# ---------------------------------------------------------------------------- the stage context
@dataclass
class StageRun:
    """Handed to each stage: where to write, how to log, checkpoint and resume, who am I."""

    stage: str
    root: Path  # the run's out_dir
    logger: JsonlLogger
    dist: Dist = field(default_factory=Dist)
    device: str = "cpu"
    seed: int = 0  # the run's base seed, the same on every rank (DistributedSampler needs that)
    show_progress: bool = True
    watch: LossWatch = field(default_factory=LossWatch)
    bar: tqdm | None = field(default=None, repr=False)  # the open progress bar, for loss warnings
    warned: set = field(default_factory=set)  # losses already warned about on stderr (once each)

    @property
    def rank_seed(self) -> int:
        """A seed of this rank's own, for what must differ across ranks (exploration noise)."""
        return self.seed + 1000 * self.dist.rank

    @property
    def dir(self) -> Path:
        return self.root / self.stage

    @property
    def is_main(self) -> bool:
        return self.dist.is_main

    def log(self, step: int, metrics: dict) -> None:
        """One log.jsonl line; a loss that exploded adds a `warning` to it and to the progress bar."""
        problems = self.watch.check(metrics)
        if problems:
            warning = "; ".join(problems.values())
            metrics = {**metrics, "warning": warning}
            if self.bar is not None:
                self.bar.set_postfix_str(f"{getattr(self.bar, 'postfix', None) or ''} WARNING {warning}".strip())
            if self.is_main and set(problems) - self.warned:
                warnings.warn(f"stage {self.stage!r} step {step}: {warning}", stacklevel=2)
            self.warned |= set(problems)
        self.logger.log(self.stage, step, metrics)

    def progress(self, total: int, initial: int = 0):
        self.bar = tqdm(
            total=total,
            initial=initial,
            desc=self.stage,
            disable=not (self.is_main and self.show_progress),
            dynamic_ncols=True,
        )
        return self.bar

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """DistributedDataParallel when running under torchrun, the module itself otherwise."""
        if not self.dist.enabled:
            return module
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [self.dist.local_rank] if self.device.startswith("cuda") else None
        return DDP(module, device_ids=ids, find_unused_parameters=True)

    def barrier(self) -> None:
        if self.dist.enabled:
            dist.barrier()

    # --- checkpoints
    def save(
        self, policy: AVAPolicy, step: int, done: bool, objects: dict | None = None, metrics: dict | None = None
    ) -> None:
        """Atomically write policy + trainer state (rank 0; all ranks wait for it)."""
        if self.is_main:
            with atomic_dir(self.dir) as tmp:
                policy.save_pretrained(tmp / "policy")
                torch.save(
                    {
                        "step": step,
                        "rng": rng_state(),
                        "objects": {k: v.state_dict() for k, v in (objects or {}).items()},
                    },
                    tmp / STATE_PT,
                )
                (tmp / STATE_JSON).write_text(
                    json.dumps({"stage": self.stage, "step": step, "done": done, "metrics": metrics or {}}, indent=2)
                    + "\n"
                )
        self.barrier()

    def snapshot(self, policy: AVAPolicy, step: int, env_steps: int) -> Path:
        """Keep the policy as it is after `step` (rank 0; weights only, atomically) for learning curves.

        It goes beside the stage's folder, <run>/<stage>_snapshots/iter_NNNN/{policy,snapshot.json}: the
        stage folder itself is swapped whole on every checkpoint. snapshot.json holds the step and env steps."""
        folder = snapshot_root(self.root, self.stage) / f"iter_{step:04d}"
        if self.is_main:
            with atomic_dir(folder) as tmp:
                policy.save_pretrained(tmp / "policy")
                meta = {"stage": self.stage, "iteration": step, "env_steps": int(env_steps)}
                (tmp / SNAPSHOT_JSON).write_text(json.dumps(meta, indent=2) + "\n")
        self.barrier()
        return folder

    def prune_snapshots(self, keep_through: int) -> list[Path]:
        """Before a stage (re)starts from step `keep_through` (0: from scratch): delete the snapshots
        past it, which came from a run that no longer exists, and what a kill left mid-snapshot
        (rank 0). A resumed run writes the later ones again. Returns the folders removed."""
        root = snapshot_root(self.root, self.stage)
        removed: list[Path] = []
        if self.is_main and root.is_dir():
            names = {n for n in [*os.listdir(root), *temp_targets(root)] if n.startswith("iter_")}
            for name in sorted(names):
                recover_interrupted_swap(root / name)
                removed += remove_stale_temps(root / name)
                folder = root / name
                iteration = _snapshot_iteration(folder) if folder.is_dir() else None
                if iteration is not None and iteration <= keep_through:
                    continue
                if folder.exists():
                    shutil.rmtree(folder, ignore_errors=True)
                    removed.append(folder)
        self.barrier()
        return removed

    def status(self) -> dict | None:
        """{"step", "done", ...} of this stage's checkpoint, or None if there is none.

        First undoes what a kill left: a half-done folder swap, and (rank 0) stale temporary folders.
        """
        recover_interrupted_swap(self.dir)
        if self.is_main:
            remove_stale_temps(self.dir)
        path = self.dir / STATE_JSON
        return json.loads(path.read_text()) if path.exists() else None

    def load_policy(self, **overrides) -> AVAPolicy:
        return AVAPolicy.from_pretrained(self.dir / "policy", device=self.device, **overrides)

    def resume(self, objects: dict) -> int:
        """Restore optimisers / schedulers / RNG from this stage's checkpoint; the step to continue from.

        weights_only=True: a trainer_state.pt planted in a shared run folder is data, not code to run.
        """
        path = self.dir / STATE_PT
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:  # torch's own message suggests weights_only=False: not repeated
            found = next((ln.strip().split(" was not")[0] for ln in str(e).splitlines() if "Unsupported" in ln), "")
            raise ValueError(
                f"{path}: refused; it holds objects other than tensors and plain values (a file "
                f"written by an older avavla does too: remove {self.dir} to rerun the stage). "
                f"{found}"
            ) from None
        for k, obj in objects.items():
            obj.load_state_dict(state["objects"][k])
        set_rng_state(state["rng"])
        return int(state["step"])


def clip_and_step(
    optimizer: torch.optim.Optimizer,
    params,
    max_norm: float,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
) -> float:
    """One optimiser step after backward: global grad-norm clip, step, schedule, zero. Returns the norm.

    A non-finite norm (a NaN or inf anywhere in the gradients) skips the step, as AMP's GradScaler does:
    one bad batch must not write NaN into every weight (the loss watch reports the loss itself)."""
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    if torch.isfinite(norm):
        optimizer.step()
    if scheduler is not None:
        scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    return float(norm)


@contextlib.contextmanager
def frozen(*modules: torch.nn.Module):
    """requires_grad False for the duration (Stage 2 freezes the action head)."""
    saved = [(p, p.requires_grad) for m in modules for p in m.parameters()]
    for p, _ in saved:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in saved:
            p.requires_grad_(flag)
