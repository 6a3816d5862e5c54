"""Does a branch update of this size hurt even when it carries no signal? (issue 9)

The control for Stage 3's branch estimator (`ppo.estimator=branch`): the same update code
(`training/branch.branch_iteration`: the antithetic surrogate, Stage 3's BC term beside it, the policy
optimiser, grad clipping), the same learning rate, pairs per step and number of steps, but every pair's
returns are random, so its slope is a random sign times a rank, and no env is stepped. The branch states are
training demonstration frames of one task instead of rollout states. Evaluate the result as the branch runs
are, on the same paired evaluation sets: if this loses as much as a branch run, the loss comes from
moving the weights by noise of that size, not from what the estimate points at. `--returns zero` makes every
slope 0, so the update is Stage 3's BC term alone: the control for the control.

    python scripts/noise_control.py runs/peg-g1 --out runs/peg-noise --task peg --steps 10 [--lr 2e-5]
    avavla eval --policy runs/peg-noise/policy --suite peg-insert-side-v3 --episodes-per-task 50 --fixed-depth 6 \\
        --seed 0 --out runs/peg-noise/evalpeg_set0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from avavla.policy import AVAPolicy
from avavla.training.branch import BranchBatch, branch_iteration
from avavla.training.config import TrainConfig
from avavla.training.pipeline import split_datasets
from avavla.training.ppo import PPOLoss, make_optimizers, untrained_modules
from avavla.training.run import JsonlLogger, StageRun, frozen
from avavla.training.supervised import EMA, batches, frame_weights


class DemoBranches:
    """Stands in for BranchRunner: branch states from demonstration frames of one task, random returns."""

    def __init__(self, ds, task: str, seed: int, action_shape: tuple[int, int], returns: str = "random"):
        self.ds, self.shape, self.returns = ds, action_shape, returns
        named = np.array([task.lower() in name.lower() for name in ds.tasks])
        self.of_task = named[np.asarray(ds.arrays["task_index"], dtype=np.int64)]  # per frame, without loading it
        if not self.of_task.any():  # frames() would draw forever
            raise SystemExit(f"--task {task!r}: no training task's instruction contains it")
        self.rng = np.random.default_rng(seed)
        self.env_steps = self.mismatches = 0  # no env: what branch_iteration reads

    def frames(self, n: int) -> dict:
        rows = []
        while len(rows) < n:  # uniform over the task's frames
            i = int(self.rng.integers(len(self.ds)))
            if self.of_task[i]:  # load only the frames kept
                rows.append(self.ds[i])
        obs = {k: torch.stack([torch.as_tensor(r[k]) for r in rows]) for k in rows[0] if k.startswith("observation.")}
        obs["task"] = [r["task"] for r in rows]
        return obs

    def collect(self, policy: AVAPolicy, n: int) -> BranchBatch:
        gen = torch.Generator().manual_seed(int(self.rng.integers(2**31)))
        return BranchBatch(
            obs=self.frames(n),
            eps=torch.randn((n, *self.shape), generator=gen),
            # "random": each slope a random sign x rank; "zero": no slope, so only the BC term trains
            r_plus=torch.randn(n, generator=gen, dtype=torch.float64) * (self.returns == "random"),
            r_minus=torch.zeros(n, dtype=torch.float64),
            branch_step=torch.zeros(n, dtype=torch.long),
        )


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a run folder with warmup/policy, train_config.json and split.json")
    p.add_argument("--out", type=Path, required=True, help="writes OUT/policy and OUT/log.jsonl")
    p.add_argument("--task", default="peg", help="branch states from training frames whose instruction has this")
    p.add_argument("--steps", type=int, default=10, help="policy-optimiser steps (the branch run's iterations)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, help="ppo.lr_policy (default: the run's)")
    p.add_argument(
        "--returns",
        choices=("random", "zero"),
        default="random",
        help="random: noise slopes (the control); zero: equal returns, so the update is the BC term alone",
    )
    args = p.parse_args(argv)
    cfg = TrainConfig.load(args.run / "train_config.json")  # its ppo section: the branch run's settings
    policy = AVAPolicy.from_pretrained(args.run / "warmup" / "policy")
    pcfg = dataclasses.replace(
        cfg.ppo,
        lr_policy=cfg.ppo.lr_policy if args.lr is None else args.lr,
        reasoning_steps=cfg.ppo.reasoning_steps or policy.max_steps,
    )
    train_ds, _ = split_datasets(cfg, json.loads((args.run / "split.json").read_text()))
    args.out.mkdir(parents=True, exist_ok=True)
    run = StageRun(stage="noise", root=args.out, logger=JsonlLogger(args.out / "log.jsonl", True), seed=args.seed)
    demos = batches(train_ds, cfg.bc.batch_size, run, weights=frame_weights(train_ds, cfg.data.sampling))  # endless
    shape = (policy.config.n_action_steps, policy.config.action_dim)
    envs = DemoBranches(train_ds, args.task, args.seed, shape, args.returns)
    torch.manual_seed(args.seed)
    with frozen(policy.model.exit_gate, *untrained_modules(policy, pcfg)):
        optimizers, params = make_optimizers(policy, pcfg)
        loss_fn = PPOLoss(policy, pcfg)
        ema = EMA(params["policy_optimizer"], 0.0)
        for step in range(1, args.steps + 1):
            metrics, _ = branch_iteration(policy, loss_fn, optimizers, params, envs, pcfg, demos, ema)
            run.log(step, {k: v for k, v in metrics.items() if k.startswith("losses/")})
            print(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if k.startswith("losses/")))
    policy.save_pretrained(args.out / "policy")
    print(f"wrote {args.out / 'policy'}")
    print("reproduce: python scripts/noise_control.py " + " ".join(shlex.quote(a) for a in argv))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
