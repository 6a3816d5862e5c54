"""Antithetic branch rollouts: a policy gradient from paired episodes that differ in one action chunk.

PPO's likelihood-ratio gradient carries ~3-6% signal per 3k-env-step rollout on peg-insert
(scripts/pg_snr.py, docs/results.md): every later action's noise and the critic's error land in each
advantage. Meta-World is deterministic, so two envs reset with the same seed and driven by the same
actions stay in the same state (common random numbers, as in TRPO's "vine" rollouts, Schulman et al.
2015, sec. 5.2). A pair runs the evaluated policy (mean reasoning, mean actions) up to a random
decision (control step) in [1, branch_max); there one env executes the mean chunk plus sigma * eps and the
other minus it, and both go on with the mean policy: `window` chunks per branch, the split's included, or
with window 0 to the episode's end (success or the step limit). The return gap is then due to eps alone:

    (R+ - R-) / (2 sigma) * eps  ~  grad_mu Q_window(s, mu)      (a central difference along eps)

where Q_window is the window's return below (the episode's with window 0), at states drawn uniformly over
the split decisions (not weighted by how often the policy visits them); backpropagating it through
mu(s; theta) gives a gradient of it for every trained weight (the reasoning runs at its mean, so the
reasoning policy, transition and encoder get it through mu).
The rollouts are the evaluated policy itself: nothing is learnt about a noisier one.

Returns are Stage 3's task reward over the window (success_reward on success, with potential-based
shaping when ppo.potential_shaping is set: the window then returns gamma^L Phi(s_L) on top, and the
Phi of the shared start cancels in the gap: hence a split at decision >= 1, where Phi(s) is known), discounted
by gamma per env step. A split begun in one collect() may finish in the next: collect between weight changes
only in measurements, or drop what is pending.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from avavla.policy import AVAPolicy
from avavla.training.config import PPOConfig
from avavla.training.ppo_rollout import EnvRunner, decide, sample_step
from avavla.training.run import clip_and_step
from avavla.training.supervised import EMA

SLOPE_TRANSFORMS = ("raw", "rank")


def branch_slopes(r_plus: torch.Tensor, r_minus: torch.Tensor, sigma: float, transform: str = "raw") -> torch.Tensor:
    """(B,) each pair's weight on its direction eps.

    "raw": (R+ - R-) / (2 sigma), the directional derivative along eps; a pair where one branch succeeds
    and the other does not outweighs the rest by orders of magnitude. "rank": its sign times the rank of
    its size in the batch over B (in (0, 1]), ES's fitness shaping (Salimans et al. 2017) in antithetic form:
    robust to those tails, at the cost of the slopes' scale. Equal sizes share their average rank (two flips,
    pairs where one branch succeeds and the other fails, weigh the same), and a zero gap stays 0."""
    if transform not in SLOPE_TRANSFORMS:
        raise ValueError(f"transform={transform!r}: expected one of {SLOPE_TRANSFORMS}")
    slope = (r_plus - r_minus).double() / (2.0 * sigma)
    if transform == "raw":
        return slope
    size, order = slope.abs().sort()
    _, tie, count = torch.unique_consecutive(size, return_inverse=True, return_counts=True)
    last = count.cumsum(0).to(slope.dtype)  # 1-based position of each run of equal sizes' last member
    ranks = torch.empty_like(slope)
    ranks[order] = (last - (count.to(slope.dtype) - 1) / 2)[tie]  # the run's average position
    return slope.sign() * ranks / len(slope)


def antithetic_surrogate(mean_chunk: torch.Tensor, eps: torch.Tensor, slope: torch.Tensor) -> torch.Tensor:
    """A loss whose gradient is minus the sum over samples of slope * eps backpropagated through the
    mean chunk, over their number: minus the policy gradient estimate.

    mean_chunk: (B, E, A) the policy's mean executed actions at the branch states (normalised, with grad);
    eps: (B, E, A) the branch directions; slope: (B,) from branch_slopes."""
    return -(slope.to(mean_chunk)[:, None, None] * eps.to(mean_chunk) * mean_chunk).sum((1, 2)).mean()


@dataclass
class BranchBatch:
    """Branch samples: the state where each pair split, its direction and the two returns."""

    obs: dict  # policy inputs at the branch states (batched), "task" a list
    eps: torch.Tensor  # (B, E, A)
    r_plus: torch.Tensor  # (B,)
    r_minus: torch.Tensor  # (B,)
    branch_step: torch.Tensor  # (B,) the decision (control step) of its episode where the pair split

    def __len__(self) -> int:
        return len(self.r_plus)


@dataclass
class _Sample:
    obs: dict  # one env's policy inputs where its pair split
    eps: torch.Tensor  # (E, A)
    r_plus: float
    r_minus: float
    branch_step: int


class BranchRunner:
    """cfg.n_envs envs in pairs (even n_envs), each pair on one task with one seed per episode."""

    def __init__(
        self,
        policy: AVAPolicy,
        tasks: list[str],
        cfg: PPOConfig,
        seed: int,
        sigma: float,
        window: int,
        branch_max: int,
        async_: bool = True,
        first_episode: int = 0,
    ):
        if cfg.n_envs < 2 or cfg.n_envs % 2:
            raise ValueError(f"ppo.n_envs={cfg.n_envs}: branch rollouts need an even number of envs (pairs)")
        if sigma <= 0 or window < 0 or branch_max < 2:
            raise ValueError(
                f"sigma={sigma}, window={window}, branch_max={branch_max}: expected > 0, >= 0 (0: to the episode's "
                "end), >= 2"
            )
        if policy.config.history:  # the pairs feed no h_{t-1}: they would not run the evaluated policy
            raise ValueError(f"history={policy.config.history}: branch rollouts support policies without history")
        # a task per pair; first_episode: fresh seeds after a resume
        self.runner = EnvRunner(policy, tasks, cfg, seed, async_=async_, first_episode=first_episode, group_size=2)
        self.cfg, self.sigma, self.window, self.branch_max = cfg, sigma, window, branch_max
        self.P, self.E = cfg.n_envs // 2, policy.config.n_action_steps
        self.rng = np.random.default_rng(seed)
        self.mismatches = 0  # pairs whose two envs were not in the same state when they split
        self.env_steps = self.duplicate_steps = 0  # all env steps; the second env's steps before its pair split
        P = self.P
        self.t, self.at, self.k = np.zeros(P, int), np.zeros(P, int), np.zeros(P, int)  # decision, split at, since
        self.ret, self.disc, self.done = np.zeros((P, 2)), np.ones((P, 2)), np.zeros((P, 2), bool)  # per branch
        self.eps: list[torch.Tensor | None] = [None] * P
        self.start_obs: list[dict | None] = [None] * P
        self._start(np.ones(P, bool))

    def _start(self, pairs: np.ndarray) -> None:
        """New episodes (one seed per pair) and new branch decisions for the pairs set in pairs (P,)."""
        n = int(pairs.sum())
        seeds = self.runner.fresh_seeds(n)  # training seeds, never an evaluation layout
        self.runner.reset_envs(np.repeat(pairs, 2), [s for s in seeds for _ in range(2)])
        self.t[pairs], self.k[pairs] = 0, -1  # k: chunks run since the split, -1 before it
        # >= 1: at a reset Phi(s_0) is unknown and execute() takes each env's first step for it, which differs
        self.at[pairs] = self.rng.integers(1, self.branch_max, n)
        self.ret[pairs], self.disc[pairs], self.done[pairs] = 0.0, 1.0, False

    def collect(self, policy: AVAPolicy, n_samples: int) -> BranchBatch:
        """Run the pairs until n_samples branches have finished (more that finish with the last chunk are dropped)."""
        if n_samples < 1:
            raise ValueError(f"n_samples={n_samples}: expected >= 1")
        samples: list[_Sample] = []
        gamma, K = self.cfg.gamma, self.cfg.reasoning_steps or policy.max_steps
        while len(samples) < n_samples:
            obs = self.runner.policy_obs()
            chunk = sample_step(policy, obs, K, "mean", "mean").action[:, : self.E].cpu()  # (N, E, A) normalised
            trunk = self.k < 0
            chunk[1::2][trunk] = chunk[0::2][trunk]  # one action for both envs of a pair until it splits
            for p in np.flatnonzero(trunk & (self.t == self.at)):
                self._split(p, obs, chunk)
            active = ~self.done.reshape(-1)  # an env whose branch ended is frozen (EpisodeLatch): not counted
            reward, ended, n_exec, _ = self.runner.execute(policy.normalizer.unaction(chunk).numpy())
            self.env_steps += int(n_exec[active].sum())
            self.duplicate_steps += int(n_exec[1::2][self.k < 0].sum())
            finished = self._account(reward.reshape(-1, 2), ended.reshape(-1, 2), n_exec.reshape(-1, 2), gamma)
            for p in np.flatnonzero(finished):
                samples.append(_Sample(self.start_obs[p], self.eps[p], *self.ret[p], int(self.at[p])))
            ended_in_trunk = (self.k < 0) & ended.reshape(-1, 2).any(1)  # the episode ended before the split
            self.t += 1
            if (finished | ended_in_trunk).any():
                self._start(finished | ended_in_trunk)
        return self._batch(samples[:n_samples])

    def _split(self, p: int, obs: dict, chunk: torch.Tensor) -> None:
        """Pair p splits now: its envs execute the mean chunk plus and minus sigma * eps."""
        a, b = 2 * p, 2 * p + 1
        if not all(torch.equal(obs[k][a], obs[k][b]) for k in obs if k != "task"):
            self.mismatches += 1
        eps = torch.randn(chunk.shape[1:], generator=torch.Generator().manual_seed(int(self.rng.integers(2**31))))
        self.eps[p] = eps
        self.start_obs[p] = {k: v[a] for k, v in obs.items()}
        mean = chunk[a].clone()
        chunk[a], chunk[b] = mean + self.sigma * eps, mean - self.sigma * eps
        self.k[p] = 0

    def _account(self, reward: np.ndarray, ended: np.ndarray, n_exec: np.ndarray, gamma: float) -> np.ndarray:
        """Add a chunk's rewards to the split pairs' returns; (P,) the pairs whose branches are complete."""
        split = self.k >= 0
        live = split[:, None] & ~self.done  # (P, 2)
        self.ret += np.where(live, self.disc * reward, 0.0)
        self.disc *= np.where(live, gamma**n_exec, 1.0)
        self.done |= live & ended
        self.k[split] += 1
        return split & (self.done.all(1) | ((self.window > 0) & (self.k >= self.window)))

    def _batch(self, samples: list[_Sample]) -> BranchBatch:
        rows = {k: [s.obs[k] for s in samples] for k in samples[0].obs}
        obs = {k: v if k == "task" else torch.stack(v) for k, v in rows.items()}
        return BranchBatch(
            obs=obs,
            eps=torch.stack([s.eps for s in samples]),
            r_plus=torch.tensor([s.r_plus for s in samples], dtype=torch.float64),
            r_minus=torch.tensor([s.r_minus for s in samples], dtype=torch.float64),
            branch_step=torch.tensor([s.branch_step for s in samples]),
        )

    def close(self) -> None:
        self.runner.close()


def mean_chunk(policy: AVAPolicy, obs: dict, n_steps: int) -> torch.Tensor:
    """(B, E, A) the evaluated policy's executed mean actions (normalised), differentiable in its weights."""
    return decide(policy, obs, n_steps, "mean", "mean").action[:, : policy.config.n_action_steps]


def branch_gradient_loss(
    policy: AVAPolicy, batch: BranchBatch, slope: torch.Tensor, n_steps: int, minibatch: int = 64
) -> float:
    """Backpropagate the antithetic surrogate with the given (B,) slopes over the batch in minibatches
    (gradients accumulate, scaled so that they sum to the batch mean). Returns the surrogate's value."""
    total, B = 0.0, len(batch)
    for lo in range(0, B, minibatch):
        idx = slice(lo, min(B, lo + minibatch))
        obs = {k: v[idx] for k, v in batch.obs.items()}
        loss = antithetic_surrogate(mean_chunk(policy, obs, n_steps), batch.eps[idx], slope[idx]) * (
            (idx.stop - idx.start) / B
        )
        loss.backward()
        total += float(loss.detach())
    return total


def branch_iteration(
    policy: AVAPolicy,
    loss_fn: torch.nn.Module,
    optimizers: dict,
    params: dict,
    envs: BranchRunner,
    cfg: PPOConfig,
    demos: Iterator[dict] | None,
    ema: EMA | None = None,
) -> tuple[dict, int]:
    """Stage 3 with ppo.estimator="branch": cfg.branch_pairs branch pairs, then one policy-optimiser step on
    their surrogate (and the demonstrations' BC term, through loss_fn, when demos are given). Returns
    (metrics, env steps). Pairs still running when the update lands finish under the new weights: their
    slopes are a step old, the small price of not restarting every pair in step (which biases the next
    batch towards early splits, see scripts/pg_snr.py --burn-in)."""
    t0, steps_before = time.perf_counter(), envs.env_steps
    policy.eval()  # the estimate is of the evaluated policy: rollouts and the surrogate both in eval mode
    batch = envs.collect(policy, cfg.branch_pairs)
    t1 = time.perf_counter()
    optimizer = optimizers["policy_optimizer"]
    optimizer.zero_grad(set_to_none=True)
    slope = branch_slopes(batch.r_plus, batch.r_minus, cfg.branch_sigma, cfg.branch_slopes)
    metrics = {"losses/branch_surrogate": branch_gradient_loss(policy, batch, slope, cfg.reasoning_steps)}
    if demos is not None:
        policy.train()  # the BC term as Stage 3 always computes it (augmentation, dropout)
        terms, stats = loss_fn(None, next(demos))
        sum(terms.values()).backward()
        metrics["losses/bc_loss"] = float(stats["bc_loss"])
    metrics["losses/policy_grad_norm"] = clip_and_step(optimizer, params["policy_optimizer"], cfg.grad_clip)
    if ema is not None:
        ema.update()
    for opt in optimizers.values():
        opt.zero_grad(set_to_none=True)
    env_steps, t2 = envs.env_steps - steps_before, time.perf_counter()
    slopes = branch_slopes(batch.r_plus, batch.r_minus, cfg.branch_sigma).abs()  # raw sizes, whatever trained
    metrics.update(
        {
            "charts/SPS": env_steps / (t2 - t0),
            "charts/rollout_SPS": env_steps / (t1 - t0),
            "charts/branch_pairs": len(batch),
            "charts/branch_return": float(torch.cat([batch.r_plus, batch.r_minus]).mean()),
            # pairs whose two branches returned differently: with success-only returns, the flips that train
            "charts/branch_differing_pairs": int((batch.r_plus != batch.r_minus).sum()),
            "charts/branch_mean_abs_slope": float(slopes.mean()),
            "charts/branch_max_abs_slope": float(slopes.max()),
            "charts/branch_state_mismatches": envs.mismatches,  # 0 while the simulator is deterministic
            "charts/mean_reasoning_iterations": float(cfg.reasoning_steps),
        }
    )
    return metrics, env_steps
