"""Stages 1 and 2 (paper appendix, Training Procedure): behaviour cloning and latent warmup.

Stage 1 trains the encoder, latent init, transition and action head on demonstrations with the
reasoning policy silent (u = 0, "initialized to output zero-mean Gaussian noise"). Stage 2
freezes the action policy and trains the reasoning policy, transition and init through the
action loss plus lambda2 * ||z_{k+1} - z_k||^2 (lambda1 = 0), with sampled u.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Mapping

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler, Sampler

from avavla.policy import AVAPolicy
from avavla.training.augment import augment_batch
from avavla.training.config import SAMPLING, SupervisedConfig
from avavla.training.run import StageRun, clip_and_step

# which parts of the model each (policy, stage) trains: AVAModel's, and CoTModel's (model/cot.py)
TRAINABLE = {
    ("ava", "bc"): ("encoder", "init", "transition", "action_head"),
    ("ava", "warmup"): ("init", "reasoning_policy", "transition"),
    ("cot", "bc"): ("encoder", "decoder", "action_head"),
}


def frame_weights(ds: Dataset, sampling: str, task_weights: Mapping[str, float] | None = None) -> np.ndarray | None:
    """Per-frame probabilities for `data.sampling`: None ("frames", uniform over frames) or, for "tasks",
    1 / (number of frames of the frame's task), normalised: every task is drawn equally often.
    `task_weights` (data.task_weights) multiplies the share of each task it names (by its env task name,
    e.g. "reach-v3", or its instruction); the others keep factor 1."""
    if sampling not in SAMPLING:
        raise ValueError(f"data.sampling={sampling!r}; expected one of {list(SAMPLING)}")
    if sampling == "frames" and not task_weights:
        return None
    task = np.asarray(ds.arrays["task_index"], dtype=np.int64)  # DemoDataset: one entry per frame
    weights = np.ones(len(task)) if sampling == "frames" else 1.0 / np.bincount(task)[task]
    if task_weights:
        weights = weights * task_factors(ds, task_weights)[task]
    return weights / weights.sum()


def task_factors(ds: Dataset, task_weights: Mapping[str, float]) -> np.ndarray:
    """data.task_weights -> a factor per task_index. A key matches a task's instruction or the env task name
    its episodes recorded (meta/episodes `task_name`, written by `avavla collect`); a key that matches no task
    of the dataset is refused, with the names it has."""
    names = [{instruction} for instruction in ds.tasks]
    eps = ds.meta.episodes
    if "task_name" in eps and "tasks" in eps:
        for instructions, name in zip(eps["tasks"], eps["task_name"]):
            for instruction in np.atleast_1d(instructions):
                if str(instruction) in ds.tasks:
                    names[ds.tasks.index(str(instruction))].add(str(name))
    factors = np.ones(len(ds.tasks))
    for key, factor in task_weights.items():
        hits = [i for i, known in enumerate(names) if key in known]
        if not hits:
            known = sorted(n for ns in names for n in ns)
            raise ValueError(f"data.task_weights names {key!r}, which is no task of this dataset; its tasks: {known}")
        factors[hits] = factor
    return factors


class WeightedEpochSampler(Sampler[int]):
    """len(weights) indices drawn with replacement from `weights` in a fixed order of `seed`; under
    torchrun each rank takes every world_size-th of the same draw, so the ranks' shards are disjoint."""

    def __init__(self, weights: np.ndarray, seed: int, rank: int = 0, world_size: int = 1):
        draw = np.random.default_rng(seed).choice(len(weights), size=len(weights), p=weights)
        self.indices = draw[rank::world_size].tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def batches(
    ds: Dataset,
    batch_size: int,
    run: StageRun,
    start_step: int = 0,
    num_workers: int = 0,
    weights: np.ndarray | None = None,
) -> Iterator[dict]:
    """Endless shuffled batches, epoch e in a fixed order of (seed, e); each rank reads its own shard
    under torchrun. start_step skips what a killed run already consumed, so a resumed run sees the
    same batches as an uninterrupted one. `weights` (frame_weights) draws frames by those
    probabilities instead of a permutation."""

    def loader(epoch: int) -> DataLoader:
        sampler: Sampler[int]
        if weights is not None:
            world = run.dist.world_size if run.dist.enabled else 1
            rank = run.dist.rank if run.dist.enabled else 0
            sampler = WeightedEpochSampler(weights, run.seed + epoch, rank, world)
        elif run.dist.enabled:
            sampler = DistributedSampler(ds, run.dist.world_size, run.dist.rank, shuffle=True, seed=run.seed)
            sampler.set_epoch(epoch)
        else:
            sampler = RandomSampler(ds, generator=torch.Generator().manual_seed(run.seed + epoch))
        return DataLoader(
            ds, batch_size=batch_size, sampler=sampler, drop_last=len(ds) >= batch_size, num_workers=num_workers
        )

    per_epoch = len(loader(0))
    epoch, skip = divmod(start_step, per_epoch)
    while True:
        for i, batch in enumerate(loader(epoch)):
            if i >= skip:
                yield batch
        epoch, skip = epoch + 1, 0


def cosine_schedule(optimizer: torch.optim.Optimizer, cfg: SupervisedConfig) -> torch.optim.lr_scheduler.LambdaLR:
    warm = min(cfg.lr_warmup_steps, cfg.steps)

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = (step - warm) / max(1, cfg.steps - warm)
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def trainable_parameters(policy: AVAPolicy, stage: str) -> list[torch.nn.Parameter]:
    """Freeze everything but the stage's parts; returns the parameters left trainable."""
    keep = TRAINABLE[(policy.name, stage)]
    for name, module in policy.model.named_children():
        for p in module.parameters():
            p.requires_grad_(name in keep)
    # pretrained backbones stay frozen when the config says so
    return [p for p in policy.parameters() if p.requires_grad]


@torch.no_grad()
def validation_loss(policy: AVAPolicy, ds: Dataset | None, cfg: SupervisedConfig, max_batches: int = 8) -> dict:
    if ds is None or len(ds) == 0:
        return {}
    policy.eval()
    losses = []
    for i, batch in enumerate(DataLoader(ds, batch_size=cfg.batch_size)):
        if i >= max_batches:
            break
        losses.append(policy(batch, u_mode="mean" if cfg.u_mode != "zero" else "zero")[1]["final_depth_loss"])
    policy.train()
    return {"val/final_depth_loss": sum(losses) / len(losses)}


def run_supervised(
    policy: AVAPolicy,
    cfg: SupervisedConfig,
    run: StageRun,
    train_ds: Dataset,
    val_ds: Dataset | None = None,
    num_workers: int = 0,
    sampling: str = "frames",
    task_weights: Mapping[str, float] | None = None,
) -> dict:
    """Train `policy` in place for cfg.steps (resuming a killed run of this stage); returns last metrics.
    `sampling` is data.sampling ("frames" or "tasks") and `task_weights` data.task_weights (frame_weights)."""
    if "latent" in policy.config.history:
        raise ValueError(
            f"model.history={policy.config.history} includes 'latent', but demonstrations carry no "
            f"previous latent z_(t-1) for Stage {run.stage!r}; train with model.history=['action']"
        )
    params = trainable_parameters(policy, run.stage)
    frozen_pretrained(policy)
    params = [p for p in params if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = cosine_schedule(optimizer, cfg)
    status = run.status()
    resuming = bool(status) and not status["done"]
    before = validation_loss(policy, val_ds, cfg) if run.stage == "warmup" and not resuming else {}
    model = run.wrap(policy.train())  # DDP broadcasts rank 0's weights: the EMA starts from those
    ema = EMA(params, cfg.ema_decay)
    objects = {"optimizer": optimizer, "scheduler": scheduler, "ema": ema}
    start = run.resume(objects) if resuming else 0
    weights = frame_weights(train_ds, sampling, task_weights)
    data = batches(train_ds, cfg.batch_size, run, start_step=start, num_workers=num_workers, weights=weights)
    logs: dict = {}
    with run.progress(cfg.steps, initial=start) as bar:
        for step in range(start, cfg.steps):
            batch = augment_batch(
                next(data),
                cfg.augment_shift,
                cfg.paraphrase,
                cfg.word_dropout,
                torch.Generator().manual_seed(run.rank_seed * 1_000_003 + step),
            )  # resumable
            loss, logs = model(batch, u_mode=cfg.u_mode, smoothness_weight=cfg.smoothness)
            loss.backward()
            logs["grad_norm"] = clip_and_step(optimizer, params, cfg.grad_clip, scheduler)
            ema.update()
            logs["lr"] = scheduler.get_last_lr()[0]
            bar.update(1)
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                bar.set_postfix(loss=f"{logs['loss']:.4f}")
                run.log(step + 1, logs)
            if (step + 1) % cfg.ckpt_every == 0 and step + 1 < cfg.steps:
                run.save(policy, step + 1, done=False, objects=objects)
    if ema.enabled:
        logs.update({f"raw_{k}": v for k, v in validation_loss(policy, val_ds, cfg).items()})
        ema.copy_to_params()
    logs.update(validation_loss(policy, val_ds, cfg))
    logs.update(warmup_check(before, logs))
    if logs:
        run.log(cfg.steps, logs)
    for p in policy.parameters():
        p.requires_grad_(True)
    frozen_pretrained(policy)
    run.save(policy, cfg.steps, done=True, objects=objects, metrics=logs)
    return logs


WARMUP_TOLERANCE = 0.10  # held-out action error may rise this much (relative) in Stage 2


def warmup_check(before: dict, after: dict) -> dict:
    """Stage 2 must not undo BC (issue 9: it raised held-out action error by 53%): log the held-out
    error before and after, and warn when it rose by more than WARMUP_TOLERANCE."""
    key = "val/final_depth_loss"
    if key not in before or key not in after:
        return {}
    rise = after[key] / max(before[key], 1e-12) - 1.0
    if rise > WARMUP_TOLERANCE:
        warnings.warn(
            f"latent warmup raised the held-out action error by {100 * rise:.0f}% "
            f"({before[key]:.4f} -> {after[key]:.4f}); lower warmup.smoothness or warmup.lr",
            stacklevel=2,
        )
    return {"val/before_final_depth_loss": before[key], "val/relative_change": rise}


class EMA:
    """Exponential moving average of parameters (decay 0: disabled); checkpointed with the optimiser.

    The average is what the stage saves when done (Diffusion Policy's and ACT's habit). Its decay
    ramps up as min(decay, (1 + n) / (10 + n)) after n updates, so a short run is not left at its
    starting weights (60 steps at 0.999 would keep 94% of the initialisation)."""

    def __init__(self, params: list[torch.nn.Parameter], decay: float):
        self.params, self.decay, self.updates = params, decay, 0
        self.shadow = [p.detach().clone() for p in params] if decay > 0 else []

    @property
    def enabled(self) -> bool:
        return self.decay > 0

    @torch.no_grad()
    def update(self) -> None:
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        self.updates += 1
        for s, p in zip(self.shadow, self.params):
            s.lerp_(p.detach(), 1.0 - decay)

    @torch.no_grad()
    def copy_to_params(self) -> None:
        for s, p in zip(self.shadow, self.params):
            p.copy_(s)

    @contextlib.contextmanager
    def averaged(self):
        """The average in the parameters for the block, the trained weights back after it (disabled: as they are)."""
        if not self.enabled:
            yield
            return
        with torch.no_grad():
            live = [p.detach().clone() for p in self.params]
            self.copy_to_params()
        try:
            yield
        finally:
            with torch.no_grad():
                for p, w in zip(self.params, live):
                    p.copy_(w)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        if len(state["shadow"]) != len(self.shadow):
            raise ValueError(f"EMA state has {len(state['shadow'])} tensors; this stage trains {len(self.shadow)}")
        self.updates = int(state["updates"])
        for s, saved in zip(self.shadow, state["shadow"]):
            s.copy_(saved)


def frozen_pretrained(policy: AVAPolicy) -> None:
    """Pretrained towers with freeze_pretrained keep requires_grad False whatever the stage."""
    if not policy.config.freeze_pretrained:
        return
    enc = policy.model.encoder
    for tower in getattr(enc.vision, "towers", []):
        tower.model.requires_grad_(False)
    if hasattr(enc.text, "model"):
        enc.text.model.requires_grad_(False)
