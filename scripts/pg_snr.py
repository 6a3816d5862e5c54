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
--lambdas measures several GAE lambdas (across control steps) on the same rollouts, paired: a smaller
lambda leans on the critic and the immediate (shaped) reward, trading variance for the critic's bias.
--estimator branch measures the antithetic branch estimator instead (training/branch.py): each estimate
is --samples pairs of envs that split once from a shared state, with the evaluated (mean) policy.
No weight changes: the script only measures.

    python scripts/pg_snr.py runs/peg-A --rollouts 4 [--set ppo.rollout_reasoning=mean] [--lambdas 0.95,0.5,0]
    python scripts/pg_snr.py runs/peg-A --rollouts 8 --estimator branch --samples 12 --sigma 0.1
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
from avavla.training.branch import SLOPE_TRANSFORMS, BranchRunner, branch_gradient_loss, branch_slopes
from avavla.training.cli import parse_sets
from avavla.training.config import TrainConfig
from avavla.training.ppo import PPOLoss, make_optimizers, set_action_log_std
from avavla.training.ppo_rollout import EnvRunner
from avavla.training.run import frozen
from avavla.utils.threads import torch_threads


def group_of(name: str) -> str:
    """A parameter's module under the model (encoder, reasoning_policy, ...); the action log-std alone."""
    return "action_log_std" if name == "model.action_head.log_std" else name.split(".")[1]


def policy_gradient(
    policy: AVAPolicy, loss_fn: PPOLoss, named: list, rollout, cfg, lam: float, perm: torch.Tensor
) -> dict[str, torch.Tensor]:
    """{group: flattened gradient} of the clipped policy term over one epoch of minibatches (their mean),
    with GAE lambda `lam` and the rollout's usable steps taken in the order `perm` (a permutation of them)."""
    advantages, returns = rollout.advantages(cfg.gamma, lam, cfg.lambda_within_step)
    batches = rollout.usable_steps()[perm].split(cfg.minibatch_size)
    for _, p in named:
        p.grad = None
    for idx in batches:
        terms, _ = loss_fn(rollout.minibatch(idx, advantages, returns))
        (terms["policy"] / len(batches)).backward()
    return grouped_gradients(named)


def grouped_gradients(named: list) -> dict[str, torch.Tensor]:
    """{group: flattened .grad} of the named parameters (zeros where none), and "all" of them together."""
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
    ap.add_argument(
        "--lambdas",
        help="comma-separated GAE lambdas to measure on the same rollouts (default: the run's ppo.gae_lambda)",
    )
    ap.add_argument(
        "--estimator",
        choices=("ppo", "branch"),
        default="ppo",
        help="ppo: the clipped likelihood-ratio term on one rollout; branch: antithetic branch rollouts from "
        "paired envs (training/branch.py), --samples pairs per estimate",
    )
    ap.add_argument("--samples", type=int, default=12, help="branch: branch pairs per gradient estimate")
    ap.add_argument("--sigma", type=float, default=0.1, help="branch: the chunk's offset, in normalised action units")
    ap.add_argument(
        "--window", type=int, default=10, help="branch: chunks each branch runs, the split's included; 0: to the end"
    )
    ap.add_argument(
        "--branch-max", type=int, default=40, help="branch: the split comes at a control step drawn from [1, this)"
    )
    ap.add_argument(
        "--burn-in", type=int, default=1, help="branch: estimates collected and dropped first (the pairs desynchronise)"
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
    if "ppo.action_log_std" in overrides:  # the checkpoint holds PPO's own log sigma; replace it only when told
        set_action_log_std(policy, cfg)
    lambdas = parse_lambdas(args.lambdas, cfg.gae_lambda)
    tasks = resolve_suite(cfg_all.suite)
    torch.manual_seed(args.seed)
    if args.estimator == "branch":
        return branch_main(args, run, overrides, policy, cfg, tasks)
    grads: dict[float, list] = {lam: [] for lam in lambdas}
    successes, t0 = [], time.perf_counter()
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
                perm = torch.randperm(len(rollout.usable_steps()))  # one minibatch order for every lambda
                for lam in lambdas:
                    grads[lam].append(policy_gradient(policy, loss_fn, named, rollout, cfg, lam, perm))
                successes += [e["success"] for e in episodes]
                norms = ", ".join(f"lambda {lam}: {grads[lam][-1]['all'].norm():.4f}" for lam in lambdas)
                print(f"rollout {i}: {steps} env steps, {len(episodes)} episodes, |g| {norms}")
        finally:
            envs.close()
    by_lambda = {lam: cosines(grads[lam]) for lam in lambdas}
    first = by_lambda[lambdas[0]]
    out = {
        "run": str(run),
        "overrides": overrides,
        "rollouts": args.rollouts,
        "env_steps_per_rollout": steps,
        "episodes": len(successes),
        "rollout_success": float(np.mean(successes)) if successes else None,
        # the first lambda's figures (the run's own unless --lambdas says otherwise), then every lambda's
        "gae_lambda": lambdas[0],
        **first,
        "by_lambda": {str(lam): v for lam, v in by_lambda.items()},
        "seconds": time.perf_counter() - t0,
    }
    report(out, {f"GAE lambda {lam}": fig for lam, fig in by_lambda.items()}, args.out)


def branch_main(args, run: Path, overrides: dict, policy: AVAPolicy, cfg, tasks: list[str]) -> None:
    """--estimator branch: args.rollouts independent estimates of args.samples branch pairs each."""
    if args.samples < 1:
        raise SystemExit(f"--samples {args.samples}: need >= 1 branch pair per estimate")
    grads: dict[str, list] = {t: [] for t in SLOPE_TRANSFORMS}  # both transforms on the same samples, paired
    slopes, t0 = [], time.perf_counter()
    K = cfg.reasoning_steps  # main() set 0 to the policy's K_max
    with frozen(policy.model.exit_gate), torch_threads(cfg.torch_threads):
        trained = {id(p) for p in make_optimizers(policy, cfg)[1]["policy_optimizer"]}
        named = [(n, p) for n, p in policy.named_parameters() if id(p) in trained]
        runner = BranchRunner(policy.eval(), tasks, cfg, args.seed, args.sigma, args.window, args.branch_max)
        try:
            for _ in range(args.burn_in):  # the first collect starts every pair at once: its samples lean early
                runner.collect(policy, args.samples)
            burnt = runner.env_steps
            for i in range(args.rollouts):
                steps_before = runner.env_steps
                batch = runner.collect(policy, args.samples)
                for transform in SLOPE_TRANSFORMS:
                    for _, p in named:
                        p.grad = None
                    slope = branch_slopes(batch.r_plus, batch.r_minus, args.sigma, transform)
                    branch_gradient_loss(policy, batch, slope, K)
                    grads[transform].append(grouped_gradients(named))
                slopes += branch_slopes(batch.r_plus, batch.r_minus, args.sigma).tolist()
                print(
                    f"estimate {i}: {runner.env_steps - steps_before} env steps, {len(batch)} pairs, "
                    f"returns differ in {int((batch.r_plus != batch.r_minus).sum())}, "
                    f"|g| raw {grads['raw'][-1]['all'].norm():.4f}"
                )
        finally:
            runner.close()
    by_transform = {t: cosines(g) for t, g in grads.items()}
    out = {
        "run": str(run),
        "estimator": "branch",
        "overrides": overrides,
        "rollouts": args.rollouts,
        "samples": args.samples,
        "sigma": args.sigma,
        "window": args.window,
        "branch_max": args.branch_max,
        "burn_in": args.burn_in,
        "env_steps_per_rollout": (runner.env_steps - burnt) / args.rollouts,
        "duplicate_env_step_share": runner.duplicate_steps / runner.env_steps,  # a pair's second trunk (burn-in too)
        "state_mismatches": runner.mismatches,  # pairs whose envs differed at the split (0: deterministic)
        "zero_slope_share": float(np.mean(np.asarray(slopes) == 0.0)),
        "mean_abs_slope": float(np.mean(np.abs(slopes))),
        "max_abs_slope": float(np.max(np.abs(slopes))),
        # raw slopes' figures, then each transform's
        **by_transform["raw"],
        "by_transform": by_transform,
        "seconds": time.perf_counter() - t0,
    }
    report(out, {f"branch, {t} slopes": fig for t, fig in by_transform.items()}, args.out)


def report(out: dict, figures: dict[str, dict], path: str | None) -> None:
    """Print each titled set of figures, then the whole result as JSON (also to path when given)."""
    for title, fig in figures.items():
        print_figures(title, fig)
    print(json.dumps(out, indent=2))
    if path:
        Path(path).write_text(json.dumps(out, indent=2) + "\n")


def print_figures(title: str, fig: dict) -> None:
    print(f"{title}:")
    for g, v in fig["by_group"].items():
        n = len(v["pairwise_cosines"])
        print(
            f"{g:>18}: mean cosine {v['mean_cosine']:+.3f} (jackknife SE {fmt_se(v['mean_cosine_se'])}) "
            f"over {n} pairs, mean |g| {v['mean_norm']:.4f}"
        )


def fmt_se(se: float | None) -> str:
    return "n/a, 2 rollouts" if se is None else f"{se:.3f}"


def parse_lambdas(text: str | None, default: float) -> list[float]:
    """--lambdas "0.95,0.5,0" -> [0.95, 0.5, 0.0]; each in [0, 1]."""
    if text is None:
        return [default]
    refusal = SystemExit(f"--lambdas {text!r}: expected comma-separated numbers in [0, 1], e.g. 0.95,0.5,0")
    try:
        lambdas = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise refusal from None
    if not lambdas or any(not 0.0 <= lam <= 1.0 for lam in lambdas):
        raise refusal
    return list(dict.fromkeys(lambdas))  # in the order given, each once


def mean_pairwise_cosine(grads: list[torch.Tensor]) -> tuple[list[float], float, float | None]:
    """Every pair's cosine, their mean, and the mean's jackknife standard error over rollouts (None below 3
    rollouts). Pairs that share a rollout are not independent; leaving one rollout out at a time accounts
    for it."""
    n = len(grads)
    cos = np.full((n, n), np.nan)  # the diagonal stays NaN: a rollout is not paired with itself
    for i, j in itertools.combinations(range(n), 2):
        cos[i, j] = cos[j, i] = float(torch.nn.functional.cosine_similarity(grads[i], grads[j], dim=0))
    pairs = cos[np.triu_indices(n, 1)]
    if n < 3:
        return pairs.tolist(), float(pairs.mean()), None
    loo = np.array([np.nanmean(np.delete(np.delete(cos, k, 0), k, 1)) for k in range(n)])
    se = float(np.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))
    return pairs.tolist(), float(pairs.mean()), se


def cosines(grads: list[dict[str, torch.Tensor]]) -> dict:
    """Signal share per module and for all weights, from the rollouts' gradients."""
    by_group = {}
    for g in grads[0]:
        pairs, mean, se = mean_pairwise_cosine([x[g] for x in grads])
        norms = [float(x[g].norm()) for x in grads]
        by_group[g] = {
            "pairwise_cosines": pairs,
            "mean_cosine": mean,
            "mean_cosine_se": se,
            "mean_norm": float(np.mean(norms)),
        }
    rho = by_group["all"]["mean_cosine"]
    return {
        "by_group": by_group,  # "all": every trained parameter; the others: one module each
        "signal_share_one_rollout": rho,
        "rollouts_for_half_signal": (1 - rho) / rho if rho > 0 else None,
    }


if __name__ == "__main__":
    main()
