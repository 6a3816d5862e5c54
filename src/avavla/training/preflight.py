"""What a run needs, checked before its first step, and the episode split it keeps.

`avavla train --stage all` on a small dataset used to die minutes in, at Stage 4, for want of
held-out episodes (issue 13): every stage still to run is checked first. The train / held-out split
is fixed when the run starts and stored as `<out_dir>/split.json`, so a later stage, or a --resume
with another data.val_fraction, validates and calibrates on the episodes the earlier stages held out.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from avavla.training.config import STAGES, TrainConfig
from avavla.training.run import STATE_JSON, check_mirrors
from avavla.utils.extras import require_extra
from avavla.utils.io import atomic_write_text

SPLIT_JSON = "split.json"
SIM_MODULES = ("metaworld", "mujoco", "gymnasium")


def pending(out: Path, stages: list[str]) -> list[str]:
    """The stages whose checkpoint does not say done."""

    def done(stage: str) -> bool:
        path = out / stage / STATE_JSON
        return path.exists() and bool(json.loads(path.read_text()).get("done"))

    return [s for s in stages if not done(s)]


def dataset_root(cfg: TrainConfig) -> Path:
    root = Path(cfg.data.root)
    if not (root / "meta" / "info.json").exists():
        raise ValueError(
            f"data.root={str(root)!r} holds no dataset (no meta/info.json); make one with "
            f"`avavla collect --suite {cfg.suite} --out {root}`"
        )
    return root


def check_preconditions(
    cfg: TrainConfig, stages: list[str], tensorboard: bool = False, wandb_project: str | None = None
) -> dict | None:
    """A ValueError naming the first unmet need of any stage still to run; else the run's episode
    split ({"train", "val", ...}), or None when no stage left reads the dataset."""
    check_mirrors(tensorboard, wandb_project)
    out = Path(cfg.out_dir)
    todo = pending(out, stages)
    if todo and todo[0] != "bc" and not (out / todo[0] / STATE_JSON).exists():
        previous = STAGES[STAGES.index(todo[0]) - 1]
        if not (out / previous / "policy" / "model.safetensors").exists():
            raise ValueError(
                f"stage {todo[0]!r} starts from the {previous!r} checkpoint, but {out / previous} "
                f"has none; run `avavla train --stage {previous}` (or --stage all) first"
            )
    rollouts = "calibrate" in todo and cfg.calibrate.frames == "rollouts"
    for stage in [s for s in todo if s == "ppo" or (s == "calibrate" and rollouts)]:
        from avavla.envs import resolve_suite

        require_extra(SIM_MODULES, "sim", f"stage {stage!r} (Meta-World rollouts)")
        resolve_suite(cfg.suite)
    if not any(reads_demos(cfg, s) for s in todo):
        return None
    from avavla.data import load_meta
    from avavla.data.dataset import check_features

    meta = load_meta(dataset_root(cfg), cfg.data.rename_map)
    m = cfg.model
    check_features(meta, m.cameras, m.image_size, m.state_dim, m.action_dim, cfg.data.resize_images)
    split = episode_split(cfg, meta)
    if not split["train"]:
        raise ValueError(f"{cfg.data.root} has no episodes to train on")
    # the risk guarantee holds only on episodes the gate never saw
    if "calibrate" in todo and not rollouts and not split["val"]:
        raise ValueError(
            f"stage 'calibrate' needs held-out episodes, and data.val_fraction={split['val_fraction']} "
            f"holds out none of the {len(split['train'])} in {cfg.data.root} (per task it holds out "
            f"round(val_fraction x episodes), none of a task with one): raise data.val_fraction or "
            f"collect more episodes per task"
        )
    return split


def reads_demos(cfg: TrainConfig, stage: str) -> bool:
    """Whether `stage` reads the demonstrations (PPO only for its BC term, Stage 4 only on demo frames)."""
    if stage == "ppo":
        return cfg.ppo.bc_coef > 0
    if stage == "calibrate":
        return cfg.calibrate.frames == "demos"
    return True


def episode_split(cfg: TrainConfig, meta) -> dict:
    """The split stored in the run folder, or a new one from data.val_fraction and seed (not yet saved)."""
    from avavla.data import split_episodes

    path = Path(cfg.out_dir) / SPLIT_JSON
    if not path.exists():
        train, val = split_episodes(meta.root, cfg.data.val_fraction, seed=cfg.seed)
        return {
            "data_root": str(meta.root),
            "val_fraction": cfg.data.val_fraction,
            "seed": cfg.seed,
            "train": train,
            "val": val,
        }
    split = json.loads(path.read_text())
    differ = [
        f"{k}={split.get(k)} (now {v})"
        for k, v in (("val_fraction", cfg.data.val_fraction), ("seed", cfg.seed))
        if split.get(k) != v
    ]
    if differ:
        warnings.warn(
            f"{path} fixed this run's episodes with {', '.join(differ)}; keeping it, so every stage "
            f"holds out the same {len(split['val'])} episodes (a new split needs a new --out)",
            stacklevel=2,
        )
    unknown = sorted(set(split["train"] + split["val"]) - set(int(e) for e in meta.episodes["episode_index"]))
    if unknown:
        raise ValueError(
            f"{path} lists episodes {unknown[:10]} that {meta.root} does not have; the run was "
            f"started on another dataset (data_root {split.get('data_root')!r})"
        )
    return split


def save_split(out: Path, split: dict | None) -> None:
    if split is not None and not (out / SPLIT_JSON).exists():
        atomic_write_text(out / SPLIT_JSON, json.dumps(split) + "\n")
