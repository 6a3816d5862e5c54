"""How much of one PPO iteration's policy gradient is signal? (issue 9)

Collects --rollouts independent rollouts (Stage 3's EnvRunner: ppo.n_envs envs x ppo.rollout_steps
control steps each, fresh episode seeds) with a Stage 3 checkpoint's policy and critic, and for each
computes the gradient of PPO's clipped policy term at the rollout weights (ratio 1, advantages from
the checkpoint's critic by the run's GAE settings, normalised per minibatch as PPO does), averaged
over one epoch of minibatches. Gradients of two independent rollouts share only their expectation
mu: E[cos(g_i, g_j)] ~ |mu|^2 / (|mu|^2 + tr Sigma) = rho, the share of signal in one rollout's
gradient (approximately: both gradients' norms are taken as equal). A batch of n rollouts has signal
share n rho / (1 + (n - 1) rho), so reaching one half takes about (1 - rho) / rho rollouts. rho is
reported for all trained weights together and for each module alone.
No weight changes: the script only measures.

    python scripts/pg_snr.py runs/peg-A --rollouts 4 [--set ppo.rollout_reasoning=mean]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

from avavla.envs import resolve_suite
from avavla.policy import AVAPolicy
from avavla.training.cli import parse_sets
from avavla.training.config import TrainConfig
from avavla.training.ppo import PPOLoss, make_optimizers
from avavla.training.ppo_rollout import EnvRunner
from avavla.training.run import frozen
from avavla.utils.threads import torch_threads


def group_of(name: str) -> str:
    """A parameter's module under the model (encoder, reasoning_policy, ...); the action log-std alone."""
    return "action_log_std" if name == "model.action_head.log_std" else name.split(".")[1]


def policy_gradient(policy: AVAPolicy, loss_fn: PPOLoss, named: list, rollout, cfg) -> dict[str, torch.Tensor]:
    """{group: flattened gradient} of the clipped policy term over one epoch of minibatches (their mean)."""
    advantages, returns = rollout.advantages(cfg.gamma, cfg.gae_lambda, cfg.lambda_within_step)
    usable = rollout.usable_steps()
    batches = usable[torch.randperm(len(usable))].split(cfg.minibatch_size)
    for _, p in named:
        p.grad = None
    for idx in batches:
        terms, _ = loss_fn(rollout.minibatch(idx, advantages, returns))
        (terms["policy"] / len(batches)).backward()
    groups: dict[str, list] = {}
    for name, p in named:
        groups.setdefault(group_of(name), []).append(torch.zeros(p.numel()) if p.grad is None else p.grad.flatten())
    out = {g: torch.cat(v) for g, v in groups.items()}
    out["all"] = torch.cat(list(out.values()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a run folder whose ppo/policy holds a trained critic (train_config.json beside it)")
    ap.add_argument("--rollouts", type=int, default=4, help="independent rollouts (>= 2)")
    ap.add_argument("--seed", type=int, default=123, help="rollout seed (not the run's: new episodes)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override the run's config for these rollouts, e.g. ppo.rollout_reasoning=mean (repeatable)",
    )
    ap.add_argument("--out", help="also write the figures as JSON here")
    args = ap.parse_args()
    if args.rollouts < 2:
        raise SystemExit(f"--rollouts {args.rollouts}: need >= 2 to compare gradients")
    run = Path(args.run)
    cfg_all = TrainConfig.load(run / "train_config.json")
    overrides = parse_sets(args.set)
    cfg_all = cfg_all.override(overrides)
    policy = AVAPolicy.from_pretrained(run / "ppo" / "policy")
    cfg = cfg_all.ppo
    if cfg.reasoning_steps == 0:
        cfg = dataclasses.replace(cfg, reasoning_steps=policy.max_steps)
    tasks = resolve_suite(cfg_all.suite)
    torch.manual_seed(args.seed)
    grads, successes, t0 = [], [], time.perf_counter()
    with frozen(policy.model.exit_gate), torch_threads(cfg.torch_threads):
        trained = {id(p) for p in make_optimizers(policy, cfg)[1]["policy_optimizer"]}
        named = [(n, p) for n, p in policy.named_parameters() if id(p) in trained]
        loss_fn = PPOLoss(policy, cfg)
        envs = EnvRunner(policy, tasks, cfg, args.seed)
        try:
            for i in range(args.rollouts):
                policy.eval()
                rollout, episodes, steps = envs.collect(policy)
                policy.train()
                grads.append(policy_gradient(policy, loss_fn, named, rollout, cfg))
                successes += [e["success"] for e in episodes]
                print(f"rollout {i}: {steps} env steps, {len(episodes)} episodes, |g| {grads[-1]['all'].norm():.4f}")
        finally:
            envs.close()
    by_group = {}
    for g in grads[0]:
        pairs = itertools.combinations(grads, 2)
        cos = [float(torch.nn.functional.cosine_similarity(a[g], b[g], dim=0)) for a, b in pairs]
        norms = [float(x[g].norm()) for x in grads]
        by_group[g] = {"pairwise_cosines": cos, "mean_cosine": float(np.mean(cos)), "mean_norm": float(np.mean(norms))}
    rho = by_group["all"]["mean_cosine"]
    out = {
        "run": str(run),
        "overrides": overrides,
        "rollouts": args.rollouts,
        "env_steps_per_rollout": steps,
        "episodes": len(successes),
        "rollout_success": float(np.mean(successes)) if successes else None,
        "by_group": by_group,  # "all": every trained parameter; the others: one module each
        "signal_share_one_rollout": rho,
        "rollouts_for_half_signal": (1 - rho) / rho if rho > 0 else None,
        "seconds": time.perf_counter() - t0,
    }
    for g, v in by_group.items():
        n = len(v["pairwise_cosines"])
        print(f"{g:>18}: mean cosine {v['mean_cosine']:+.3f} over {n} pairs, mean |g| {v['mean_norm']:.4f}")
    print(json.dumps(out, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
