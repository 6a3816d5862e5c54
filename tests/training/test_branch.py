"""Antithetic branch rollouts (training/branch.py): the estimator's arithmetic and the paired envs."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from avavla.policy import AVAPolicy
from avavla.training.branch import (
    BranchBatch,
    BranchRunner,
    antithetic_surrogate,
    branch_gradient_loss,
    branch_slopes,
)
from avavla.training.config import PPOConfig, TrainConfig
from avavla.utils.fake import fake_obs


def test_central_differences_along_the_basis_recover_a_quadratic_returns_gradient():
    # R(x) = -|x - x*|^2: a central difference is exact for a quadratic, so along the d basis directions the
    # surrogate's gradient is -grad R(mu) / d (the batch mean of slope_i * e_i)
    E, A, sigma = 2, 3, 0.3
    mu = torch.randn(1, E, A, dtype=torch.float64)
    target = torch.randn(E, A, dtype=torch.float64)
    ret = lambda x: -((x - target) ** 2).sum()  # noqa: E731
    d = E * A
    eps = torch.eye(d, dtype=torch.float64).reshape(d, E, A)
    r_plus = torch.stack([ret(mu[0] + sigma * e) for e in eps])
    r_minus = torch.stack([ret(mu[0] - sigma * e) for e in eps])
    chunks = mu.expand(d, E, A).clone().requires_grad_(True)
    antithetic_surrogate(chunks, eps, branch_slopes(r_plus, r_minus, sigma)).backward()
    true_grad = -2.0 * (mu[0] - target)  # dR/dmu
    torch.testing.assert_close(-chunks.grad.sum(0), true_grad / d)


def test_equal_returns_give_no_gradient_and_the_sign_follows_the_better_branch():
    eps = torch.ones(2, 1, 1)
    chunk = torch.zeros(2, 1, 1, requires_grad=True)
    antithetic_surrogate(chunk, eps, branch_slopes(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 1.0]), 0.1)).backward()
    assert chunk.grad[0].item() == 0.0  # both branches returned 1: nothing to learn
    assert chunk.grad[1].item() > 0.0  # - eps did better: gradient descent on the loss moves mu along - eps


def test_rank_slopes_keep_signs_and_order_and_bound_the_tails():
    r_plus, r_minus = torch.tensor([1.0, 0.0, 0.30, 0.21]), torch.tensor([0.0, 0.02, 0.31, 0.20])
    raw = branch_slopes(r_plus, r_minus, 0.1)
    torch.testing.assert_close(raw, torch.tensor([5.0, -0.1, -0.05, 0.05], dtype=torch.float64))
    rank = branch_slopes(r_plus, r_minus, 0.1, "rank")
    assert torch.equal(rank.sign(), raw.sign()) and rank.abs().max() == 1.0  # the success pair: rank 4 of 4
    assert rank[0] / rank[1].abs() == 4.0 / 3.0  # not 50: the tail no longer outweighs the rest
    assert rank[2] == -rank[3] == -1.5 / 4  # equal sizes (0.05) share the average of ranks 1 and 2
    with pytest.raises(ValueError, match="expected one of"):
        branch_slopes(r_plus, r_minus, 0.1, "ranks")


def test_rank_slopes_weigh_equal_flips_alike_and_keep_zero_gaps_at_zero():
    # success-only returns: three flips (one branch succeeds), five pairs that agree
    r_plus = torch.tensor([1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0])
    r_minus = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    rank = branch_slopes(r_plus, r_minus, 0.1, "rank")
    flips = torch.tensor([0, 2, 4])
    torch.testing.assert_close(rank[flips], torch.tensor([7.0, -7.0, 7.0], dtype=torch.float64) / 8)  # ranks 6-8
    assert rank[[1, 3, 5, 6, 7]].abs().max() == 0.0


def test_branch_runner_refuses_odd_env_counts_and_policies_with_history():
    train = TrainConfig.preset_config("tiny")
    with pytest.raises(ValueError, match="even number of envs"):
        BranchRunner(AVAPolicy(train.model), ["reach-v3"], dataclasses.replace(train.ppo, n_envs=3), 0, 0.1, 2, 2)
    with_history = AVAPolicy(dataclasses.replace(train.model, history=("action",)))
    with pytest.raises(ValueError, match="without history"):
        BranchRunner(with_history, ["reach-v3"], dataclasses.replace(train.ppo, n_envs=2), 0, 0.1, 2, 2)


def test_branch_returns_discount_per_env_step_and_ignore_a_frozen_env():
    # three pairs: 0 and 1 have split (0 earlier: it has a return and a discount so far), 2 is on its trunk
    runner = object.__new__(BranchRunner)  # the bookkeeping alone, no envs
    runner.window = 2
    runner.k = np.array([0, 0, -1])
    runner.ret, runner.disc = np.array([[0.5, 0.5], [0.0, 0.0], [0.0, 0.0]]), np.array([[0.9, 0.9], [1, 1], [1, 1]])
    runner.done = np.array([[False, True], [False, False], [False, False]])  # pair 0's second env already ended
    reward = np.array([[1.0, 1.0], [0.25, 0.0], [3.0, 3.0]])  # the ended env's latch repeats its last reward
    ended = np.array([[False, False], [True, False], [False, False]])
    n_exec = np.array([[4, 4], [2, 4], [4, 4]])
    finished = runner._account(reward, ended, n_exec, gamma=0.5)
    np.testing.assert_allclose(runner.ret, [[1.4, 0.5], [0.25, 0.0], [0.0, 0.0]])  # trunk rewards not counted
    np.testing.assert_allclose(runner.disc, [[0.9 / 16, 0.9], [0.25, 1 / 16], [1, 1]])
    assert runner.done.tolist() == [[False, True], [True, False], [False, False]]
    assert runner.k.tolist() == [1, 1, -1] and finished.tolist() == [False, False, False]
    finished = runner._account(np.zeros((3, 2)), np.zeros((3, 2), bool), n_exec, gamma=0.5)
    assert finished.tolist() == [True, True, False]  # window 2 reached by both split pairs


def test_window_zero_runs_each_pair_until_both_branches_end():
    runner = object.__new__(BranchRunner)
    runner.window = 0
    runner.k = np.array([0, 0])
    runner.ret, runner.disc = np.zeros((2, 2)), np.ones((2, 2))
    runner.done = np.zeros((2, 2), bool)
    n_exec, ones = np.full((2, 2), 4), np.ones((2, 2))
    for _ in range(50):  # five times the default window: an episode that has not ended keeps its pair running
        assert not runner._account(np.zeros((2, 2)), np.zeros((2, 2), bool), n_exec, gamma=0.99).any()
    ended = np.array([[True, False], [True, True]])  # pair 0: one branch succeeded, the other runs on
    assert runner._account(ones, ended, n_exec, gamma=0.99).tolist() == [False, True]
    first = runner.ret[0].copy()
    ended = np.array([[False, True], [False, False]])
    assert runner._account(ones, ended, n_exec, gamma=0.99).tolist() == [True, True]
    assert runner.ret[0, 0] == first[0] and runner.ret[0, 1] > first[1]  # only the live branch still earns


@pytest.mark.sim
def test_pairs_split_from_one_state_and_their_returns_train_the_policy():
    train = TrainConfig.preset_config("tiny")
    cfg = dataclasses.replace(train.ppo, n_envs=4, max_episode_steps=40, potential_shaping=True)
    policy = AVAPolicy(train.model).eval()
    runner = BranchRunner(policy, ["reach-v3", "push-v3"], cfg, seed=0, sigma=0.5, window=3, branch_max=4, async_=False)
    try:
        assert runner.runner.tasks[0] == runner.runner.tasks[1] != runner.runner.tasks[2] == runner.runner.tasks[3]
        batch = runner.collect(policy, 6)
    finally:
        runner.close()
    E, A = policy.config.n_action_steps, policy.config.action_dim
    assert len(batch) == 6 and batch.eps.shape == (6, E, A) and len(batch.obs["task"]) == 6
    assert runner.mismatches == 0  # Meta-World is deterministic: a pair's two envs agree until they split
    assert torch.all((batch.branch_step >= 1) & (batch.branch_step < 4))  # Phi(s) is known from decision 1 on
    # 40-step episodes (10 chunks) that an untrained policy does not finish: every finished sample ran a trunk of
    # branch_step chunks on both envs, then 3 chunks each; each pair adds at most one cycle unfinished or dropped
    trunks, cycles = int(batch.branch_step.sum()) * E, int((batch.branch_step + 3).sum()) * 2 * E
    assert trunks <= runner.duplicate_steps <= trunks + runner.P * 3 * E
    assert cycles <= runner.env_steps <= cycles + runner.P * 2 * (3 + 3) * E
    assert torch.all(batch.r_plus != batch.r_minus)  # shaped returns: a sigma 0.5 chunk moves the arm measurably
    params = [p for p in policy.parameters() if p.requires_grad]
    for p in params:
        p.grad = None
    branch_gradient_loss(
        policy, batch, branch_slopes(batch.r_plus, batch.r_minus, 0.5), policy.max_steps, minibatch=4
    )  # two minibatches
    head = policy.model.action_head
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    reasoning = policy.model.reasoning_policy
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in reasoning.parameters())  # through mu


def test_gradient_minibatches_sum_to_the_whole_batch_gradient():
    policy = AVAPolicy(TrainConfig.preset_config("tiny").model).eval()
    obs = fake_obs(policy.config, batch_size=5)
    E, A = policy.config.n_action_steps, policy.config.action_dim
    g = torch.Generator().manual_seed(0)
    batch = BranchBatch(
        obs, torch.randn(5, E, A, generator=g), torch.randn(5, generator=g), torch.zeros(5), torch.zeros(5)
    )
    grads = []
    for minibatch in (5, 2):
        policy.zero_grad(set_to_none=True)
        branch_gradient_loss(policy, batch, branch_slopes(batch.r_plus, batch.r_minus, 0.2), 2, minibatch=minibatch)
        grads.append(policy.model.action_head.trunk[-1].weight.grad.clone())
    assert grads[0].abs().sum() > 0
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-6)


def test_branch_estimator_settings_are_validated():
    with pytest.raises(ValueError, match="even n_envs"):
        PPOConfig(estimator="branch", n_envs=3)
    with pytest.raises(ValueError, match="branch_max=1"):
        PPOConfig(estimator="branch", branch_max=1)
    with pytest.raises(ValueError, match="branch_window >= 0"):
        PPOConfig(estimator="branch", branch_window=-1)
    with pytest.raises(ValueError, match="branch_slopes"):
        PPOConfig(estimator="branch", branch_slopes="ranked")
    PPOConfig(estimator="branch", n_envs=4)  # a valid one


@pytest.mark.sim
@pytest.mark.parametrize("trained", ["all", "action_head"])
def test_stage3_with_the_branch_estimator_trains_an_l1_head_and_logs_its_figures(tmp_path, trained):
    from avavla.training.ppo import run_ppo
    from avavla.training.run import JsonlLogger, StageRun

    train = TrainConfig.preset_config("tiny")
    policy = AVAPolicy(dataclasses.replace(train.model, action_head="l1"))  # mean actions only: no Gaussian needed
    cfg = dataclasses.replace(
        train.ppo,
        estimator="branch",
        iterations=2,
        n_envs=2,
        branch_pairs=2,
        branch_window=2,
        branch_max=3,
        max_episode_steps=40,
        potential_shaping=True,
        trained=trained,
    )
    head = policy.model.action_head.trunk[-1].weight.detach().clone()
    others = {n: p.detach().clone() for n, p in policy.model.named_parameters() if not n.startswith("action_head.")}
    gate = {k: v.clone() for k, v in policy.model.exit_gate.state_dict().items()}
    run = StageRun(stage="ppo", root=tmp_path, logger=JsonlLogger(tmp_path / "log.jsonl", True), show_progress=False)
    metrics = run_ppo(policy, cfg, run, ["reach-v3"], async_envs=False)
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    for key in ("losses/branch_surrogate", "charts/branch_pairs", "charts/branch_mean_abs_slope", "charts/SPS"):
        assert all(key in r for r in rows), key
    assert rows[0]["charts/branch_pairs"] == 2 and rows[-1]["charts/branch_state_mismatches"] == 0
    for r in rows:  # a pair that differs has a non-zero slope, and only such pairs do
        assert 0 <= r["charts/branch_differing_pairs"] <= 2
        assert (r["charts/branch_differing_pairs"] > 0) == (r["charts/branch_mean_abs_slope"] > 0)
    assert metrics["charts/env_steps"] > 0 and run.status()["done"]
    assert not torch.equal(head, policy.model.action_head.trunk[-1].weight)  # one optimiser step per iteration
    for k, v in policy.model.exit_gate.state_dict().items():
        torch.testing.assert_close(v, gate[k])  # Stage 4 calibrates the gate
    moved = {n for n, p in policy.model.named_parameters() if n in others and not torch.equal(p, others[n])}
    if trained == "action_head":  # ppo.trained froze the rest for the stage, and gave it back afterwards
        assert not moved
    else:
        assert any(n.startswith("encoder.") for n in moved) and not any(n.startswith("exit_gate.") for n in moved)
    assert all(p.requires_grad for p in policy.parameters())


class QuadraticEnvs:
    """Stands in for EnvRunner inside BranchRunner: every env sees one fixed observation, and a chunk earns
    -||a - 0.3||^2 over its normalised actions, so each pair's exact directional derivative is known."""

    def __init__(self, policy, tasks, cfg, seed, async_=True, first_episode=0, group_size=1):
        self.policy, self.N = policy, cfg.n_envs
        self.obs = {k: torch.as_tensor(v) for k, v in fake_obs(policy.config, 1).items() if k != "task"}

    def fresh_seeds(self, n):
        return list(range(n))

    def reset_envs(self, mask, seeds):
        pass

    def policy_obs(self):
        obs = {k: v.expand(self.N, *v.shape[1:]).clone() for k, v in self.obs.items()}
        obs["task"] = ["reach-v3"] * self.N
        return obs

    def execute(self, chunk):
        a = self.policy.normalizer.action(torch.as_tensor(chunk, dtype=torch.float32))
        reward = -(a - 0.3).pow(2).sum((1, 2)).double().numpy()
        return reward, np.zeros(self.N, bool), np.full(self.N, chunk.shape[1]), []

    def close(self):
        pass


def test_a_pairs_plus_branch_is_the_env_that_ran_mean_plus_sigma_eps(monkeypatch):
    # the whole path from the split to the slope, through the runner's env order: the slope must equal the exact
    # derivative of the return along eps at the mean chunk, sign included, so training climbs the return
    import avavla.training.branch as branch_module
    from avavla.training.branch import mean_chunk

    monkeypatch.setattr(branch_module, "EnvRunner", QuadraticEnvs)
    train = TrainConfig.preset_config("tiny")
    cfg = dataclasses.replace(train.ppo, n_envs=6, gamma=1.0)
    policy = AVAPolicy(train.model).eval()
    sigma = 0.05
    runner = BranchRunner(policy, ["reach-v3"], cfg, seed=0, sigma=sigma, window=1, branch_max=3, async_=False)
    batch = runner.collect(policy, 9)
    mu = mean_chunk(policy, batch.obs, cfg.reasoning_steps or policy.max_steps).detach().double()  # as it ran
    assert mu.abs().max() < 1 - 4 * sigma  # no action clipped: the central difference is exact for a quadratic
    slope = branch_slopes(batch.r_plus, batch.r_minus, sigma)
    exact = (batch.eps.double() * -2 * (mu - 0.3)).sum((1, 2))  # eps . grad R(mu)
    torch.testing.assert_close(slope, exact, atol=1e-3, rtol=1e-3)
    assert (slope > 0).any() and (slope < 0).any()  # both signs occur: a swapped pair would fail above
