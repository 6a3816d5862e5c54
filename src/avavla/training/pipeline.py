"""The four stages in order, each resumable: `train(cfg, stages)` is what `avavla train` runs.

A stage starts from the previous stage's checkpoint (`<out_dir>/<previous>/policy`); a stage
whose checkpoint says done is skipped, one that was killed continues from its last checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

from avavla.policy import AVAPolicy, policy_class
from avavla.training.config import POLICY_STAGES, STAGES, TrainConfig
from avavla.training.preflight import check_preconditions, dataset_root, save_split
from avavla.training.run import (
    JsonlLogger,
    StageRun,
    init_distributed,
    rank_device,
    seed_everything,
)
from avavla.training.supervised import batches, frame_weights, run_supervised
from avavla.utils.names import lookup


def resolve_stages(stage: str, policy: str = "ava") -> list[str]:
    """--stage (a name, a comma list or "all": every stage `policy` has) -> the stages in pipeline order."""
    if stage == "all":
        return list(POLICY_STAGES[policy])
    names = stage.split(",")
    for name in names:
        lookup("stage", name, dict.fromkeys((*STAGES, "all")))
    check_stages(policy, names)
    return [s for s in STAGES if s in names]


def check_stages(policy: str, stages: list[str]) -> None:
    other = [s for s in stages if s not in POLICY_STAGES[policy]]
    if other:
        raise ValueError(
            f"policy {policy!r} trains in stage(s) {list(POLICY_STAGES[policy])} only; {other} act on "
            f"AVA-VLA's latent reasoning loop and exit gate, which it does not have (run --stage bc)"
        )


def split_datasets(cfg: TrainConfig, split: dict):
    """(train, validation or None) DemoDatasets of the run's split.json episodes."""
    from avavla.data import DemoDataset

    root = dataset_root(cfg)
    train_eps, val_eps = split["train"], split["val"]
    m = cfg.model
    kw = dict(
        chunk_size=m.chunk_size,
        cameras=list(m.cameras),
        image_size=m.image_size,
        state_dim=m.state_dim,
        action_dim=m.action_dim,
        rename_map=cfg.data.rename_map,
        resize_images=cfg.data.resize_images,
    )
    return DemoDataset(root, episodes=train_eps, **kw), (DemoDataset(root, episodes=val_eps, **kw) if val_eps else None)


def _initial_policy(cfg: TrainConfig, stage: str, out: Path, device: str, data) -> AVAPolicy:
    if stage == "bc":
        from avavla.data import load_stats

        model = cfg.model.with_overrides({"device": device})
        return policy_class(model).for_dataset(model, load_stats(dataset_root(cfg), cfg.data.rename_map), data()[0])
    previous = STAGES[STAGES.index(stage) - 1]
    path = out / previous / "policy"
    if not (path / "model.safetensors").exists():
        raise ValueError(
            f"stage {stage!r} starts from the {previous!r} checkpoint, but {path} does not exist; "
            f"run `avavla train --stage {previous}` (or --stage all) first"
        )
    return AVAPolicy.from_pretrained(path, device=device)


def ppo_augment(cfg: TrainConfig, seed: int):
    """ppo.augment: Stage 3's supervised batches augmented with Stage 1's settings (a batch -> a copy), else None."""
    if not cfg.ppo.augment:
        return None
    import torch

    from avavla.training.augment import augment_batch

    gen, b = torch.Generator().manual_seed(seed * 1_000_003 + 7), cfg.bc
    return lambda batch: augment_batch(batch, b.augment_shift, b.paraphrase, b.word_dropout, gen)


def _run_stage(stage: str, policy: AVAPolicy, cfg: TrainConfig, run: StageRun, data) -> dict:
    if stage in ("bc", "warmup"):
        return run_supervised(
            policy,
            getattr(cfg, stage),
            run,
            *data(),
            num_workers=cfg.data.num_workers,
            sampling=cfg.data.sampling,
            task_weights=cfg.data.task_weights,
        )
    if stage == "ppo":
        from avavla.envs import resolve_suite
        from avavla.training.ppo import run_ppo

        demos = None
        if cfg.ppo.bc_coef > 0:
            train_ds = data()[0]
            weights = frame_weights(train_ds, cfg.data.sampling, cfg.data.task_weights)
            demos = batches(train_ds, cfg.bc.batch_size, run, weights=weights)
        augment = ppo_augment(cfg, run.rank_seed)
        return run_ppo(policy, cfg.ppo, run, resolve_suite(cfg.suite), demos=demos, augment=augment)
    from avavla.training.calibrate import run_calibrate

    if cfg.calibrate.frames == "rollouts":
        from avavla.envs import resolve_suite

        return run_calibrate(policy, cfg.calibrate, run, tasks=resolve_suite(cfg.suite))
    train_ds, val_ds = data()  # held-out episodes exist: check_preconditions refused a run without them
    return run_calibrate(
        policy,
        cfg.calibrate,
        run,
        batches(train_ds, cfg.calibrate.batch_size, run),
        batches(val_ds, cfg.calibrate.batch_size, run),
    )


def train(
    cfg: TrainConfig,
    stages: list[str],
    resume: bool = False,
    show_progress: bool = True,
    tensorboard: bool = False,
    wandb_project: str | None = None,
) -> dict:
    """Run `stages` (in pipeline order) into cfg.out_dir; returns {stage: metrics}.

    Every stage still to run is checked before the first step (check_preconditions)."""
    check_stages(cfg.policy, stages)
    out = Path(cfg.out_dir)
    existing = [s for s in stages if (out / s / "trainer_state.json").exists()]
    if existing and not resume:
        raise ValueError(
            f"{out} already has checkpoints for {existing}; pass --resume to continue them or choose another --out"
        )
    split = check_preconditions(cfg, stages, tensorboard, wandb_project)
    d = init_distributed(cfg.model.device)
    device = rank_device(cfg.model.device, d)
    if d.is_main:
        out.mkdir(parents=True, exist_ok=True)
        cfg.save(out / "train_config.json")
        save_split(out, split)
    logger = JsonlLogger(out / "log.jsonl", d.is_main, tensorboard, wandb_project)
    cache: dict = {}

    def data():
        if "ds" not in cache:
            cache["ds"] = split_datasets(cfg, split)
        return cache["ds"]

    results, policy = {}, None
    for stage in stages:
        run = StageRun(stage, out, logger, d, device, cfg.seed, show_progress)
        status = run.status()
        if status and status["done"]:
            policy, results[stage] = run.load_policy(), {"skipped": "done", **status.get("metrics", {})}
            continue
        logger.rewind(stage, status["step"] if status else None)  # a killed run's lines past its checkpoint
        run.prune_snapshots(status["step"] if status else 0)  # and its snapshots past it
        seed_everything(cfg.seed + STAGES.index(stage))  # same init on every rank; DDP also broadcasts
        if status:
            policy = run.load_policy()
        elif policy is None or stage == "bc":
            policy = _initial_policy(cfg, stage, out, device, data)
        results[stage] = _run_stage(stage, policy, cfg, run, data)
    if d.is_main:
        (out / "train_summary.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    return results
