"""Stage 3 PPO: the decision-sequence layout, an update on a bandit with a known optimum, and a
smoke run on Meta-World reach-v3 that checkpoints, is killed and resumes."""

import dataclasses
import json
import os

import numpy as np
import pytest
import torch

import avavla.training.ppo as ppo_module
from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.config import TRAINED_MODULES, PPOConfig, TrainConfig
from avavla.training.gae import gae
from avavla.training.ppo import PPOLoss, make_optimizers, ppo_update, run_ppo, untrained_modules
from avavla.training.ppo_rollout import Rollout, reasoning_rewards, sample_step
from avavla.training.run import JsonlLogger, StageRun, frozen, snapshot_root
from avavla.utils.fake import fake_obs

CLEANRL_KEYS = (
    "losses/policy_loss",
    "losses/value_loss",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
    "losses/reasoning_entropy",
    "charts/SPS",
    "charts/mean_reasoning_iterations",
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors: intra-op threads only contend on a busy 2-core box (run_ppo does the same)."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def tiny_policy(**overrides) -> AVAPolicy:
    torch.manual_seed(0)
    return AVAPolicy(AVAConfig.preset("tiny", action_head="gaussian", **overrides))


def stage_run(root) -> StageRun:
    return StageRun(stage="ppo", root=root, logger=JsonlLogger(root / "log.jsonl", True), show_progress=False)


def policy_obs(cfg: AVAConfig, batch_size: int) -> dict:
    obs = {k: (torch.as_tensor(v) if k != "task" else v) for k, v in fake_obs(cfg, batch_size).items()}
    obs["observation.prev_action"] = torch.zeros(batch_size, cfg.action_dim)
    return obs


# ---------------------------------------------------------------------------- decision sequence
def test_rollout_flattens_steps_into_one_decision_sequence():
    # T = 2 control steps, N = 1 env, K = 1: decisions u, a, u, a. The chunks ran 2 and 3 env
    # steps, so the action decisions discount by gamma^2 and gamma^3; 1 inside a control step.
    T, N, K, gamma, lam = 2, 1, 1, 0.9, 0.95
    rewards = torch.tensor([[[-0.1, 0.0]], [[-0.2, 1.0]]])  # (T, N, K+1)
    values = torch.tensor([[[0.3, 0.4]], [[0.5, 0.6]]])
    z = lambda *s: torch.zeros(*s)  # noqa: E731
    rollout = Rollout(
        obs={},
        tasks=["t"],
        u=z(T, N, K, 2),
        action=z(T, N, 4, 4),
        log_prob=z(T, N, K + 1),
        values=values,
        rewards=rewards,
        dones=torch.tensor([[0.0], [0.0]]),
        n_exec=torch.tensor([[2.0], [3.0]]),
        last_value=torch.tensor([0.7]),
        reasoning_entropy=z(T, N, K),
    )
    discounts = torch.tensor([1.0, gamma**2, 1.0, gamma**3])[:, None]
    adv, ret = rollout.advantages(gamma, lam, lam_within=lam)  # lambda per decision
    flat_adv, flat_ret = gae(
        rewards.flatten()[:, None], values.flatten()[:, None], torch.zeros(4, 1), discounts, lam, torch.tensor([0.7])
    )
    torch.testing.assert_close(adv.flatten(), flat_adv.flatten())
    torch.testing.assert_close(ret.flatten(), flat_ret.flatten())
    # lambda per control step (the default): 1 from u_k to the next decision of the same step
    adv, _ = rollout.advantages(gamma, lam)
    per_step, _ = gae(
        rewards.flatten()[:, None],
        values.flatten()[:, None],
        torch.zeros(4, 1),
        discounts,
        torch.tensor([1.0, lam, 1.0, lam])[:, None],
        torch.tensor([0.7]),
    )
    torch.testing.assert_close(adv.flatten(), per_step.flatten())
    assert not torch.allclose(adv.flatten(), flat_adv.flatten())


# ---------------------------------------------------------------------------- a bandit with a known optimum
A_STAR = 0.5  # every executed action dimension should go to 0.5 (normalised units)


def bandit_rollout(policy: AVAPolicy, obs: dict, cfg: PPOConfig) -> tuple[Rollout, dict]:
    """One control step per episode (N = batch, T = 1); task reward -(a - a*)^2 summed over the executed part."""
    B, E = len(obs["task"]), policy.config.n_action_steps
    policy.eval()
    dec = sample_step(policy, obs, cfg.reasoning_steps, cfg.rollout_actions, cfg.rollout_reasoning)
    reward = -(dec.action[:, :E] - A_STAR).pow(2).sum((1, 2))  # (B,)
    rollout = Rollout.stack(
        [obs],
        [dec],
        [reward],
        [torch.ones(B, dtype=torch.bool)],
        [torch.full((B,), E)],
        obs["task"],
        torch.zeros(B),
        cfg,
    )
    stats = {
        "distance": float((dec.action[:, :E].mean() - A_STAR).abs()),
        "reward": float(reward.mean()),
        "reasoning_entropy": float(dec.reasoning_entropy.mean()),
    }
    return rollout, stats


def train_bandit(entropy_coef: float, rounds: int = 6, rollout_reasoning: str = "sample") -> tuple[dict, dict]:
    policy = tiny_policy()
    obs = policy_obs(policy.config, 16)
    cfg = PPOConfig(
        reasoning_steps=2,
        lr_policy=3e-3,
        lr_critic=1e-3,
        epochs=2,
        minibatch_size=8,
        entropy_coef=entropy_coef,
        smoothness_coef=0.0,
        rollout_actions="sample",
        rollout_reasoning=rollout_reasoning,
    )
    with frozen(policy.model.exit_gate):
        optimizers, params = make_optimizers(policy, cfg)
        loss_fn = PPOLoss(policy, cfg)
        _, before = bandit_rollout(policy, obs, cfg)
        for _ in range(rounds):
            rollout, _ = bandit_rollout(policy, obs, cfg)
            policy.train()
            metrics = ppo_update(loss_fn, optimizers, params, rollout, cfg)
        _, after = bandit_rollout(policy, obs, cfg)
    assert all(k in metrics for k in CLEANRL_KEYS[:6])
    return before, after


@pytest.fixture(scope="module")
def bandit():
    return {coef: train_bandit(coef) for coef in (0.0, 0.05)}


def test_update_moves_the_action_mean_to_the_optimum(bandit):
    # measured: distance 0.53 -> 0.13, mean reward -3.2 -> -1.3 after 6 rounds
    before, after = bandit[0.0]
    assert after["distance"] < 0.5 * before["distance"]
    assert after["reward"] > before["reward"] + 1.0


def test_mean_reasoning_trains_through_the_action_decision_alone():
    before, after = train_bandit(0.0, rollout_reasoning="mean")
    # measured: distance 0.44 -> 0.12 after 6 rounds (sampled reasoning: 0.42 -> 0.08), u never sampled
    assert after["distance"] < 0.5 * before["distance"]
    assert before["reasoning_entropy"] == after["reasoning_entropy"] == 0.0
    policy = tiny_policy()
    obs = policy_obs(policy.config, 3)
    policy.eval().set_exit(tau=2.0, min_steps=2, max_steps=2)
    with torch.no_grad():
        policy.model.action_head.log_std.fill_(-12.0)  # a noiseless chunk is the evaluated one
    dec = sample_step(policy, obs, 2, "sample", "mean")
    torch.testing.assert_close(
        policy.normalizer.unaction(dec.action), policy.predict_action_chunk(obs), atol=1e-4, rtol=0
    )
    assert torch.equal(dec.u_log_prob, torch.zeros_like(dec.u_log_prob))
    cfg = PPOConfig(reasoning_steps=2, rollout_actions="sample", rollout_reasoning="mean")
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 4), cfg)
    adv, ret = rollout.advantages(cfg.gamma, cfg.gae_lambda)
    with torch.no_grad():
        policy.model.reasoning_policy.mean.weight.add_(0.05)  # pi_phi's means move: the stored u are not replayed
        stats = PPOLoss(policy, cfg)(rollout.minibatch(torch.arange(4), adv, ret))[1]
    assert stats["approx_kl"] > 0
    with pytest.raises(ValueError, match="no stochastic decision"):
        PPOConfig(rollout_reasoning="mean")


def test_norm_adv_false_keeps_advantages_in_return_units():
    # at the rollout's own weights every ratio is 1, so the clipped loss is -mean(advantage): 0 once
    # standardised, the raw mean (and 10x it for 10x the advantages) when norm_adv is off
    policy = tiny_policy()
    cfg = PPOConfig(reasoning_steps=2, rollout_actions="sample", rollout_reasoning="mean")
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 4), cfg)
    adv, ret = rollout.advantages(cfg.gamma, cfg.gae_lambda)
    adv = adv + 0.3  # a nonzero mean whatever the bandit gave
    idx = torch.arange(4)
    raw = dataclasses.replace(cfg, norm_adv=False)
    with torch.no_grad():
        normed = PPOLoss(policy, cfg)(rollout.minibatch(idx, adv, ret))[1]["policy_loss"]
        kept = PPOLoss(policy, raw)(rollout.minibatch(idx, adv, ret))[1]["policy_loss"]
        scaled = PPOLoss(policy, raw)(rollout.minibatch(idx, 10 * adv, ret))[1]["policy_loss"]
    assert abs(float(normed)) < 1e-5
    assert (
        float(kept) == pytest.approx(-float(adv.flatten(0, 1)[idx][:, -1:].mean()), abs=1e-5) and abs(float(kept)) > 0.1
    )
    assert float(scaled) == pytest.approx(10 * float(kept), rel=1e-4)


def test_a_minibatch_of_one_control_step_has_a_finite_loss():
    # with the chunk the only decision, one control step is one advantage, whose unbiased std is NaN: a real
    # run's weights all went NaN at iteration 17 when its informative steps left a minibatch of one
    policy = tiny_policy()
    cfg = PPOConfig(reasoning_steps=2, rollout_actions="sample", rollout_reasoning="mean")
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 4), cfg)
    adv, ret = rollout.advantages(cfg.gamma, cfg.gae_lambda)
    terms, _ = PPOLoss(policy, cfg)(rollout.minibatch(torch.arange(1), adv, ret))
    assert torch.isfinite(sum(terms.values()))


def test_entropy_penalty_shrinks_the_reasoning_policy(bandit):
    # the paper penalises H(pi_phi) (denoising): measured 3.35 -> 0.5 nats with lambda1 = 0.05, ~3.6 without
    (before, penalised), (_, free) = bandit[0.05], bandit[0.0]
    assert penalised["reasoning_entropy"] < before["reasoning_entropy"] - 1.5
    assert penalised["reasoning_entropy"] < free["reasoning_entropy"] - 1.5
    assert penalised["distance"] < 0.5 * before["distance"]  # the task is still learnt


def test_bc_term_joins_the_loss():
    policy = tiny_policy()
    cfg = PPOConfig(reasoning_steps=2, minibatch_size=4, bc_coef=0.5, rollout_actions="sample")
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 4), cfg)
    adv, ret = rollout.advantages(cfg.gamma, cfg.gae_lambda)
    policy.train()
    terms, stats = PPOLoss(policy, cfg)(
        rollout.minibatch(torch.arange(4), adv, ret), fake_obs(policy.config, 4, with_action=True)
    )
    assert set(terms) == {"policy", "value", "reasoning_entropy", "smoothness", "log_std_floor", "bc"}
    torch.testing.assert_close(terms["bc"], 0.5 * stats["bc_loss"])
    sum(terms.values()).backward()
    assert policy.model.action_head.trunk[0].weight.grad is not None


def test_target_kl_stops_the_update_before_the_policy_moves_far():
    def update(target_kl):
        torch.manual_seed(0)
        policy = tiny_policy()
        cfg = PPOConfig(reasoning_steps=2, lr_policy=2e-4, epochs=4, minibatch_size=4, rollout_actions="sample")
        cfg = dataclasses.replace(cfg, target_kl=target_kl)
        rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 16), cfg)
        with frozen(policy.model.exit_gate):
            optimizers, params = make_optimizers(policy, cfg)
            loss_fn = PPOLoss(policy, cfg)
            policy.train()
            metrics = ppo_update(loss_fn, optimizers, params, rollout, cfg)
            adv, ret = rollout.advantages(cfg.gamma, cfg.gae_lambda)
            with torch.no_grad():  # KL of the updated policy to the rollout's on every step
                kl = loss_fn(rollout.minibatch(torch.arange(16), adv, ret))[1]["approx_kl"]
        return metrics, float(kl)

    free, free_kl = update(None)
    assert free["charts/update_steps"] == 4 * 4 and free["charts/update_stopped_early"] == 0.0
    bounded, bounded_kl = update(0.02)
    assert bounded["charts/update_stopped_early"] == 1.0
    assert 1 <= bounded["charts/update_steps"] < 16  # the first minibatch starts at KL 0 and steps
    # measured: 2 of 16 steps, KL 0.027 against 0.217 after all 16
    assert bounded_kl < 0.25 * free_kl, (bounded_kl, free_kl)
    with pytest.raises(ValueError, match="target_kl"):
        PPOConfig(target_kl=0.0)


def test_the_ema_follows_every_policy_step_and_not_the_critics():
    from avavla.training.supervised import EMA

    policy = tiny_policy()
    cfg = PPOConfig(reasoning_steps=2, lr_policy=1e-3, epochs=2, minibatch_size=4, rollout_actions="sample")
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 8), cfg)
    with frozen(policy.model.exit_gate):
        optimizers, params = make_optimizers(policy, cfg)
        ema = EMA(params["policy_optimizer"], 0.99)
        start = [p.detach().clone() for p in params["policy_optimizer"]]
        policy.train()
        metrics = ppo_update(PPOLoss(policy, cfg), optimizers, params, rollout, cfg, ema=ema)
        assert ema.updates == metrics["charts/update_steps"] == 4
        ppo_update(PPOLoss(policy, cfg), optimizers, params, rollout, cfg, critic_only=True, ema=ema)
    assert ema.updates == 4  # the critic's warm-up steps leave it alone
    moved = [(s - p).abs().max() for s, p in zip(ema.shadow, start)]
    raw = [(p.detach() - q).abs().max() for p, q in zip(params["policy_optimizer"], start)]
    assert 0 < max(moved) < max(raw)  # the average trails the raw weights
    with pytest.raises(ValueError, match="ema_decay"):
        PPOConfig(ema_decay=1.0)


def test_reasoning_decisions_earn_no_reward_by_default():
    policy = tiny_policy()
    dec = sample_step(policy, policy_obs(policy.config, 3), 2)
    assert torch.equal(reasoning_rewards(dec, PPOConfig()), torch.zeros(3, 2))
    paper = PPOConfig(reasoning_reward="paper")
    expected = -paper.entropy_coef * dec.reasoning_entropy - paper.smoothness_coef * dec.smoothness
    torch.testing.assert_close(reasoning_rewards(dec, paper), expected)
    with torch.no_grad():  # the measured trap: once sigma < 0.242 the paper's reward pays for every iteration
        policy.model.reasoning_policy.log_std.bias.fill_(-3.0)
    narrow = sample_step(policy, policy_obs(policy.config, 3), 2)
    assert (reasoning_rewards(narrow, paper) > 0).all()
    assert torch.equal(reasoning_rewards(narrow, PPOConfig()), torch.zeros(3, 2))


def test_mean_rollouts_execute_the_action_evaluation_runs():
    """rollout_actions="mean" with a noiseless pi_phi: the rollout's chunk is predict_action_chunk's."""
    policy = tiny_policy()
    with torch.no_grad():
        policy.model.reasoning_policy.log_std.bias.fill_(-30.0)
    policy.model.reasoning_policy.log_std_range = (-30.0, 1.0)
    obs = policy_obs(policy.config, 3)
    policy.eval().set_exit(tau=2.0, min_steps=2, max_steps=2)
    evaluated = policy.predict_action_chunk(obs)
    dec = sample_step(policy, obs, 2, "mean")
    torch.testing.assert_close(policy.normalizer.unaction(dec.action), evaluated, atol=1e-5, rtol=0)
    assert torch.equal(dec.action_log_prob, torch.zeros_like(dec.action_log_prob))
    sampled = sample_step(policy, obs, 2, "sample")
    assert (policy.normalizer.unaction(sampled.action) - evaluated).abs().max() > 1e-2


def test_chunk_log_prob_scores_only_the_executed_actions():
    policy = tiny_policy()
    dec = sample_step(policy, policy_obs(policy.config, 3), 2)
    E = policy.config.n_action_steps
    n_exec = torch.tensor([E, 1, 0])
    lp = dec.log_prob(n_exec)
    assert lp.shape == (3, 3)
    torch.testing.assert_close(
        lp[:, -1], torch.stack([dec.action_log_prob[0].sum(), dec.action_log_prob[1, 0], torch.tensor(0.0)])
    )
    torch.testing.assert_close(lp[:, :-1], dec.u_log_prob)


def test_critic_only_update_leaves_the_policy_alone():
    policy = tiny_policy()
    cfg = PPOConfig(reasoning_steps=2, minibatch_size=4, epochs=1)
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 4), cfg)
    optimizers, params = make_optimizers(policy, cfg)
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    policy.train()
    ppo_update(PPOLoss(policy, cfg), optimizers, params, rollout, cfg, critic_only=True)
    moved = {n for n, p in policy.named_parameters() if not torch.equal(p, before[n])}
    assert moved and all(n.startswith("model.critic.") for n in moved)


@pytest.mark.parametrize("trained", ["action_head", "reasoning"])
def test_trained_modules_alone_move_in_an_update(trained):
    policy = tiny_policy()
    cfg = PPOConfig(reasoning_steps=2, minibatch_size=4, epochs=1, trained=trained, rollout_actions="sample")
    rollout, _ = bandit_rollout(policy, policy_obs(policy.config, 4), cfg)
    before = {n: p.detach().clone() for n, p in policy.model.named_parameters()}
    with frozen(*untrained_modules(policy, cfg)):
        optimizers, params = make_optimizers(policy, cfg)
        policy.train()
        ppo_update(PPOLoss(policy, cfg), optimizers, params, rollout, cfg)
    moved = {n.split(".")[0] for n, p in policy.model.named_parameters() if not torch.equal(p, before[n])}
    assert moved == {*TRAINED_MODULES[trained], "critic"}


def test_sgd_moves_each_weight_by_lr_times_its_gradient_on_the_first_step():
    policy = tiny_policy()
    cfg = PPOConfig(optimizer="sgd", lr_policy=0.1)
    optimizers, params = make_optimizers(policy, cfg)
    weight = policy.model.action_head.trunk[-1].weight
    before = weight.detach().clone()
    (weight * torch.arange(weight.numel()).reshape(weight.shape)).sum().backward()  # grad = 0, 1, 2, ...
    optimizers["policy_optimizer"].step()
    # Adam would move each weight by ~lr whatever its gradient; SGD by lr x gradient (0 where it is 0)
    torch.testing.assert_close(
        before - weight.detach(), 0.1 * torch.arange(weight.numel()).reshape(weight.shape).float()
    )
    with pytest.raises(ValueError, match="ppo.optimizer"):
        PPOConfig(optimizer="lion")
    with pytest.raises(ValueError, match="ppo.trained"):
        PPOConfig(trained="head")
    with pytest.raises(ValueError, match="rollout_actions=sample"):
        PPOConfig(trained="action_head")  # mean actions: the head takes no PPO decision
    PPOConfig(trained="action_head", estimator="branch", n_envs=4)  # the branch estimate trains it through mu


def test_l1_head_is_refused_with_a_fix(tmp_path):
    policy = AVAPolicy(AVAConfig.preset("tiny"))
    with pytest.raises(ValueError, match="action_head='gaussian'"):
        run_ppo(policy, PPOConfig(), stage_run(tmp_path), ["reach-v3"])


# ---------------------------------------------------------------------------- Meta-World smoke run
class Killed(Exception):
    pass


@pytest.mark.sim
def test_run_ppo_on_reach_logs_checkpoints_and_resumes(tmp_path, monkeypatch):
    train = TrainConfig.preset_config("tiny")
    # max_episode_steps=10: episodes end within each iteration of 8 control steps x 2 env steps
    # ema_decay: the EMA is checkpointed and comes back on resume with the optimisers
    cfg = dataclasses.replace(train.ppo, iterations=2, ckpt_every=1, max_episode_steps=10, ema_decay=0.9)
    policy = AVAPolicy(train.model.with_overrides({"action_head": "gaussian"}))
    gate = {k: v.clone() for k, v in policy.model.exit_gate.state_dict().items()}

    real_update, calls = ppo_module.ppo_update, []

    def killed_in_second_update(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise Killed
        return real_update(*args, **kwargs)

    monkeypatch.setattr(ppo_module, "ppo_update", killed_in_second_update)
    with pytest.raises(Killed):
        run_ppo(policy, cfg, stage_run(tmp_path), ["reach-v3"], async_envs=False)
    monkeypatch.undo()
    run = stage_run(tmp_path)
    assert run.status()["step"] == 1 and not run.status()["done"]
    assert (run.dir / "policy" / "model.safetensors").exists()

    resumed = run.load_policy()
    metrics = run_ppo(resumed, cfg, run, ["reach-v3"], async_envs=False)
    assert run.status()["step"] == 2 and run.status()["done"]
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]  # the resumed run continued at iteration 2
    for row in rows:
        assert all(k in row for k in CLEANRL_KEYS + ("charts/success_rate", "charts/episode_return"))
        assert row["charts/mean_reasoning_iterations"] == cfg.reasoning_steps
    assert metrics["charts/env_steps"] == rows[0]["charts/env_steps"] * 2  # the step count carried over
    for k, v in resumed.model.exit_gate.state_dict().items():
        torch.testing.assert_close(v, gate[k])  # Stage 4 calibrates g_omega; PPO leaves it alone
    assert all(p.requires_grad for p in resumed.model.exit_gate.parameters())


def test_snapshots_keep_the_policy_of_every_nth_iteration_beside_the_stage(tmp_path):
    train = TrainConfig.preset_config("tiny")
    cfg = dataclasses.replace(train.ppo, iterations=3, snapshot_every=1, max_episode_steps=10)
    policy = AVAPolicy(train.model.with_overrides({"action_head": "gaussian"}))
    run = stage_run(tmp_path)
    run_ppo(policy, cfg, run, ["reach-v3"], async_envs=False)
    root = snapshot_root(tmp_path, "ppo")
    # the last iteration's policy is the stage's own: snapshots hold the ones before it
    assert sorted(p.name for p in root.iterdir()) == ["iter_0001", "iter_0002"]
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    for row in rows[:2]:
        meta = json.loads((root / f"iter_{row['step']:04d}" / "snapshot.json").read_text())
        assert meta == {"stage": "ppo", "iteration": row["step"], "env_steps": row["charts/env_steps"]}
    first = AVAPolicy.from_pretrained(root / "iter_0001" / "policy").model.state_dict()
    final = run.load_policy().model.state_dict()
    assert any(not torch.equal(first[k], final[k]) for k in first)  # two more updates moved it
    with pytest.raises(ValueError, match="snapshot_every"):
        PPOConfig(snapshot_every=-1)


def test_a_restarted_stage_drops_the_snapshots_past_its_checkpoint_and_what_a_kill_left(tmp_path):
    policy = tiny_policy()
    run = stage_run(tmp_path)
    for it in (1, 2, 5):
        run.snapshot(policy, it, 10 * it)
    root = snapshot_root(tmp_path, "ppo")
    dead = 2**22 + 12345  # above the default pid_max: no live process owns these temporaries
    (root / f".iter_0003.tmp-{dead}-abc123").mkdir()  # a kill while a snapshot was being written
    os.replace(root / "iter_0005", root / f".iter_0005.old-{dead}")  # a kill between atomic_dir's renames
    (root / "iter_0006").mkdir()  # no snapshot.json: not one a StageRun wrote whole
    removed = run.prune_snapshots(2)
    assert sorted(p.name for p in root.iterdir()) == ["iter_0001", "iter_0002"]
    assert {p.name for p in removed} >= {f".iter_0003.tmp-{dead}-abc123", "iter_0005", "iter_0006"}
    run.prune_snapshots(0)  # a stage started from scratch keeps none of an earlier run's
    assert list(root.iterdir()) == []


def test_rloo_advantages_and_uninformative_groups():
    from avavla.training.ppo_rollout import rloo_advantages

    adv, informative = rloo_advantages([1, 0, 0, 1, 1, 1, 1, 1], 4)
    # group 1: R = (1, 0, 0, 1): R_i - mean of the other three
    assert adv[:4].tolist() == pytest.approx([1 - 1 / 3, -2 / 3, -2 / 3, 1 - 1 / 3])
    assert informative.tolist() == [True] * 4 + [False] * 4  # all succeeded: dropped
    assert adv[4:].tolist() == [0.0] * 4


def test_discounted_group_returns_rank_faster_successes_higher():
    from avavla.training.ppo_rollout import episode_returns, rloo_advantages

    # 2 episodes, 3 chunks: the first succeeds at its 6th env step (chunks of 4 and 2, then frozen),
    # the second at its 11th (4 + 4 + 3); a frozen env's chunk executes nothing and earns nothing
    rewards = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    n_execs = torch.tensor([[4, 4], [2, 4], [0, 3]])
    assert episode_returns(rewards, n_execs, 1.0).tolist() == [1.0, 1.0]
    assert episode_returns(rewards, n_execs, 0.9).tolist() == pytest.approx([0.9**5, 0.9**10])
    assert not rloo_advantages(episode_returns(rewards, n_execs, 1.0), 2)[1].any()  # both succeeded: dropped
    adv, informative = rloo_advantages(episode_returns(rewards, n_execs, 0.9), 2)
    assert informative.all() and adv[0] > 0 > adv[1]
    with pytest.raises(ValueError, match="group_gamma"):
        PPOConfig(group_gamma=0.0)


def test_failure_credit_ranks_near_misses_above_wide_misses_and_below_any_success():
    from avavla.training.ppo_rollout import episode_returns, failure_credit, rloo_advantages

    # one group of 4: a success at its 11th env step, a near miss (best shaped 9.8), a wide miss (3.0), and a
    # failure whose best shaped reward is above the cap (clipped to 1)
    rewards = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    n_execs = torch.tensor([[8, 8, 8, 8], [3, 8, 8, 8]])
    success = np.array([True, False, False, False])
    returns = episode_returns(rewards, n_execs, 0.99)
    credited = failure_credit(returns, success, np.array([10.0, 9.8, 3.0, 12.0]), 0.5)
    assert credited.tolist() == pytest.approx([0.99**10, 0.49, 0.15, 0.5])
    adv, informative = rloo_advantages(credited, 4)
    assert informative.all() and adv[0] > adv[3] > adv[1] > adv[2]
    # an all-failure group is informative now; with success-only returns it was dropped
    fails = failure_credit(np.zeros(4), np.zeros(4, bool), np.array([9.0, 5.0, 5.0, 5.0]), 0.5)
    assert rloo_advantages(fails, 4)[1].all() and not rloo_advantages(np.zeros(4), 4)[1].any()
    grouped = dict(advantage="grouped", n_envs=4, group_size=4)
    PPOConfig(**grouped, failure_credit=0.5)
    with pytest.raises(ValueError, match="any success outranks any failure"):  # 0.995^499 = 0.08 < 0.5
        PPOConfig(**grouped, failure_credit=0.5, group_gamma=0.995)
    with pytest.raises(ValueError, match="advantage='grouped'"):
        PPOConfig(failure_credit=0.5)
    with pytest.raises(ValueError, match="set one of them"):
        PPOConfig(**grouped, failure_credit=0.5, shaped_reward=True)


def test_potential_shaping_telescopes_and_never_pays_hovering_over_success():
    from avavla.training.ppo_rollout import potential_shaping

    gamma = 0.99
    phi = np.array([0.2, 0.5, 0.9, 0.95])  # Phi(s_0..s_3) of one episode, chunks of 4, 4, 2 env steps
    n_exec, elapsed = np.array([4, 4, 2]), np.array([0, 4, 8])  # env steps before each control step

    def discounted_sum(success_at_end: bool) -> float:
        success = np.array([False, False, success_at_end])
        f = np.concatenate(
            [
                potential_shaping(phi[t : t + 1], phi[t + 1 : t + 2], n_exec[t : t + 1], success[t : t + 1], gamma)
                for t in range(3)
            ]
        )
        return float((gamma**elapsed * f).sum())

    # the shaping adds what the end state is worth minus what the start was: -Phi(s_0) for a success (its end is
    # absorbing, Phi = 0), so success-only returns keep their order, and gamma^L Phi(s_L) - Phi(s_0) otherwise
    assert discounted_sum(True) == pytest.approx(-0.2, abs=1e-6)
    assert discounted_sum(False) == pytest.approx(gamma**10 * 0.95 - 0.2, abs=1e-6)
    # each step towards the goal is credited at once
    assert potential_shaping(np.array([0.2]), np.array([0.5]), np.array([4]), np.array([False]), gamma)[0] > 0
    # hovering next to the goal earns (gamma^n - 1) Phi < 0 a step: never more than succeeding
    hover = potential_shaping(np.array([0.98]), np.array([0.98]), np.array([4]), np.array([False]), gamma)[0]
    assert hover == pytest.approx((gamma**4 - 1) * 0.98, rel=1e-5) and hover < 0
    PPOConfig(potential_shaping=True)
    with pytest.raises(ValueError, match="advantage='gae'"):
        PPOConfig(potential_shaping=True, advantage="grouped", n_envs=4, group_size=4)
    with pytest.raises(ValueError, match="hovering"):
        PPOConfig(potential_shaping=True, shaped_reward=True)


@pytest.mark.sim
def test_potential_shaping_adds_phi_differences_to_the_task_reward_of_real_envs():
    from avavla.training.ppo_rollout import SHAPED_REWARD_MAX, EnvRunner, potential_shaping

    train = TrainConfig.preset_config("tiny")
    cfg = dataclasses.replace(train.ppo, n_envs=2, max_episode_steps=12, potential_shaping=True)
    policy = AVAPolicy(train.model)
    runner = EnvRunner(policy, ["reach-v3", "push-v3"], cfg, seed=0, async_=False)
    rng = np.random.default_rng(0)
    try:
        assert np.isnan(runner.phi).all()  # nothing stepped yet
        runner.execute(rng.uniform(-1, 1, (2, 1, 4)))  # one env step: Phi is that step's shaped reward / 10
        np.testing.assert_allclose(runner.phi, np.clip(runner.ep_best / SHAPED_REWARD_MAX, 0, 1))
        chunk = rng.uniform(-1, 1, (2, 3, 4))
        reward, ended, n_exec, _ = runner.execute(chunk)
        assert not ended.any() and np.all((runner.phi >= 0) & (runner.phi <= 1))
        for _ in range(3):  # 1 + 3 + 9 > 12 env steps: the last chunk ends both episodes by the step limit
            before, ret_before = runner.phi.copy(), runner.ep_return.copy()
            reward, ended, n_exec, finished = runner.execute(chunk)
            sparse = runner.ep_return - ret_before  # the task reward: no success here, so 0
            expected = sparse + potential_shaping(before, runner.phi, n_exec, np.zeros(2, bool), cfg.gamma)
            np.testing.assert_allclose(reward, expected, rtol=1e-5, atol=1e-6)
            assert np.all(sparse == 0.0) and np.any(reward != 0.0)
        assert ended.all() and all(e["return"] == 0.0 for e in finished)  # logged returns leave the shaping out
        best = np.array([e["best_shaped_reward"] for e in finished]) / SHAPED_REWARD_MAX
        assert np.all(runner.phi <= best + 1e-9)  # Phi is the last step's shaped reward, at most the episode's best
        runner.next_history(chunk, torch.zeros(2, train.model.latent_dim), ended, n_exec)
        assert np.isnan(runner.phi).all()  # reset: Phi(s_0) unknown again
    finally:
        runner.close()


@pytest.mark.sim
def test_grouped_rollouts_share_a_seed_and_train_on_informative_episodes(tmp_path):
    from avavla.training.ppo_rollout import EnvRunner, failure_credit, rloo_advantages

    train = TrainConfig.preset_config("tiny")
    cfg = dataclasses.replace(train.ppo, advantage="grouped", group_size=2, n_envs=4, max_episode_steps=12)
    policy = AVAPolicy(train.model)
    runner = EnvRunner(policy, ["reach-v3", "push-v3"], cfg, seed=0, async_=False)
    try:
        assert runner.tasks[0] == runner.tasks[1] != runner.tasks[2] == runner.tasks[3]
        seeds = runner._group_seeds()
        assert seeds[0] == seeds[1] != seeds[2] == seeds[3]
        rollout, episodes, env_steps = runner.collect_groups(policy.eval())
        runner.cfg = dataclasses.replace(cfg, failure_credit=0.5)  # the same failures, ranked by how close they came
        credited = runner.collect_groups(policy.eval())[0]
        best = runner.ep_best.copy()
    finally:
        runner.close()
    assert not credited.success.any() and credited.valid.any()
    expected = rloo_advantages(failure_credit(np.zeros(4), np.zeros(4, bool), best, 0.5), 2)[0]
    torch.testing.assert_close(credited.fixed_advantages[0], torch.from_numpy(expected).float())
    assert len(episodes) == 4 and env_steps == sum(e["length"] for e in episodes)
    assert all(0.0 <= e["best_shaped_reward"] <= 10.0 for e in episodes)  # Meta-World v3's shaped range
    assert sorted(e["task"] for e in episodes) == ["push-v3", "push-v3", "reach-v3", "reach-v3"]
    assert rollout.valid.shape == rollout.dones.shape and rollout.dones.sum() == 4  # each episode ends once
    assert rollout.success.shape == (4,) and sorted(rollout.success.tolist()) == sorted(e["success"] for e in episodes)
    adv, ret = rollout.advantages(cfg.gamma, cfg.gae_lambda)
    assert torch.equal(adv[..., 0], rollout.fixed_advantages)
    loss_fn, (optimizers, params) = PPOLoss(policy, cfg), make_optimizers(policy, cfg)
    metrics = ppo_update(loss_fn, optimizers, params, rollout, cfg)
    assert metrics["charts/trained_steps_fraction"] == pytest.approx(float(rollout.valid.mean()))
    # an untrained policy fails every episode: nothing informative, nothing trained; with signal it trains
    rollout.valid = torch.ones_like(rollout.valid)
    rollout.fixed_advantages = torch.randn_like(rollout.fixed_advantages)
    before = policy.model.reasoning_policy.mean.weight.detach().clone()
    metrics = ppo_update(loss_fn, optimizers, params, rollout, cfg)
    assert metrics["charts/trained_steps_fraction"] == 1.0 and "losses/approx_kl" in metrics
    assert not torch.equal(before, policy.model.reasoning_policy.mean.weight)


def test_episode_metrics_give_each_tasks_success_rate():
    from avavla.training.ppo import episode_metrics

    ep = [("reach-v3", True), ("reach-v3", False), ("push-v3", True), ("push-v3", True)]
    m = episode_metrics([{"task": t, "success": s, "return": float(s), "length": 10} for t, s in ep])
    assert m["charts/success_rate"] == 0.75 and m["charts/episodes"] == 4
    assert m["charts/success_rate/reach-v3"] == 0.5 and m["charts/success_rate/push-v3"] == 1.0
    one = episode_metrics([{"task": "reach-v3", "success": True, "return": 1.0, "length": 3}])
    assert not any(k.startswith("charts/success_rate/") for k in one)  # one task: the overall rate says it
    assert episode_metrics([]) == {"charts/episodes": 0}
    assert "charts/failure_best_shaped_reward" not in m  # no failure carried a shaped reward
    near = [
        {"task": "reach-v3", "success": s, "return": 0.0, "length": 9, "best_shaped_reward": b}
        for s, b in ((False, 9.0), (False, 8.0), (True, 10.0))
    ]
    assert episode_metrics(near)["charts/failure_best_shaped_reward"] == 8.5  # the failures' mean only


def test_action_log_std_sets_the_rollout_noise_of_a_fresh_stage_only():
    from avavla.training.ppo import set_action_log_std

    policy = tiny_policy()
    set_action_log_std(policy, PPOConfig())  # None: the checkpoint's sigma stays
    assert policy.model.action_head.log_std.detach().tolist() == [-1.0] * policy.config.action_dim
    set_action_log_std(policy, PPOConfig(rollout_actions="sample", action_log_std=-2.5))
    assert policy.model.action_head.log_std.detach().tolist() == [-2.5] * policy.config.action_dim
    assert policy.model.action_head.log_std.requires_grad  # PPO may still move it
    with pytest.raises(ValueError, match="action_log_std"):
        PPOConfig(rollout_actions="sample", action_log_std=3.0)
    with pytest.raises(ValueError, match="rollout_actions=sample"):  # mean rollouts never use the sigma
        PPOConfig(action_log_std=-2.0)
    bins = AVAPolicy(AVAConfig.preset("tiny", action_head="bins"))
    with pytest.raises(ValueError, match="action_head='gaussian'"):
        set_action_log_std(bins, PPOConfig(rollout_actions="sample", action_log_std=-2.0))
