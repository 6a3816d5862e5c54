"""Does Stage 3's supervised term alone move a policy off its held-out optimum? (issue 9)

Takes a Stage 2 checkpoint and runs only the demonstration BC term that Stage 3 adds (`ppo.bc_coef`),
with Stage 3's optimiser (Adam, lr_policy, grad clip), for --steps steps, and prints the held-out
action error (the final depth's loss on the run's validation episodes) before and after, for:
  plain:   Stage 3's batches as they are (no augmentation, raw weights)
  augment: the batches augmented as BC trains (random shift, rewording, word dropout)
  ema:     augmented, and the EMA of the weights (decay 0.999) scored instead of the raw ones
No env is stepped: it isolates the optimisation from RL.

    python scripts/stage3_drift.py runs/s0 --steps 960
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import torch

from avavla.policy import AVAPolicy
from avavla.training.augment import augment_batch
from avavla.training.config import TrainConfig
from avavla.training.pipeline import split_datasets
from avavla.training.ppo import PPOLoss, make_optimizers
from avavla.training.run import JsonlLogger, StageRun, clip_and_step, frozen
from avavla.training.supervised import EMA, batches, frame_weights, validation_loss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a training run directory with warmup/policy, split.json, train_config.json")
    ap.add_argument("--steps", type=int, default=960, help="BC-term steps (30 iterations x 32 = 960)")
    ap.add_argument("--val-batches", type=int, default=32)
    args = ap.parse_args()
    torch.manual_seed(0)
    cfg = TrainConfig.load(args.run / "train_config.json")
    split = json.loads((args.run / "split.json").read_text())
    train_ds, val_ds = split_datasets(cfg, split)
    start = AVAPolicy.from_pretrained(args.run / "warmup" / "policy")
    val = lambda p: validation_loss(p, val_ds, cfg.warmup, args.val_batches)["val/final_depth_loss"]  # noqa: E731
    rows = {"warmup (start)": val(start)}
    for variant in ("plain", "augment", "ema"):
        policy = copy.deepcopy(start)
        run = StageRun(
            stage="drift",
            root=Path("/tmp/stage3_drift"),
            logger=JsonlLogger(Path("/tmp/stage3_drift/log.jsonl"), False),
            show_progress=False,
        )
        data = batches(train_ds, cfg.bc.batch_size, run, weights=frame_weights(train_ds, cfg.data.sampling))
        with frozen(policy.model.exit_gate):
            optimizers, params = make_optimizers(policy, cfg.ppo)
            loss_fn = PPOLoss(policy, cfg.ppo)
            ema = EMA(params["policy_optimizer"], 0.999 if variant == "ema" else 0.0)
            gen = torch.Generator().manual_seed(0)
            policy.train()
            for _ in range(args.steps):
                batch = next(data)
                if variant != "plain":
                    b = cfg.bc
                    batch = augment_batch(batch, b.augment_shift, b.paraphrase, b.word_dropout, gen)
                terms, _ = loss_fn(None, batch)
                sum(terms.values()).backward()
                clip_and_step(optimizers["policy_optimizer"], params["policy_optimizer"], cfg.ppo.grad_clip)
                ema.update()
            if ema.enabled:
                ema.copy_to_params()
        rows[variant] = val(policy)
    base = rows["warmup (start)"]
    for name, v in rows.items():
        print(f"{name:16s} held-out action error {v:.4f} ({100 * (v / base - 1):+.1f}%)")
    print(f"reproduce: python scripts/stage3_drift.py {args.run} --steps {args.steps} --val-batches {args.val_batches}")


if __name__ == "__main__":
    main()
