"""Stage 4: lookahead labels on hand tables, gate BCE on a separable set, the exit rule of the
sweep against the inference loop, and run_calibrate end to end on a synthetic dataset."""

import json

import numpy as np
import pytest
import torch

from avavla.config import AVAConfig
from avavla.data import DemoDataset, load_stats, make_synthetic_dataset, split_episodes
from avavla.policy import AVAPolicy
from avavla.training.calibrate import (
    CALIBRATION_JSON,
    NEVER_EXIT_TAU,
    action_error,
    collect,
    exit_depths,
    gate_scores,
    lookahead_labels,
    run_calibrate,
    train_gate,
)
from avavla.training.config import CalibrateConfig
from avavla.training.run import JsonlLogger, StageRun

TINY = AVAConfig.preset("tiny")


# ---------------------------------------------------------------------------- fixtures
pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = make_synthetic_dataset(
        tmp_path_factory.mktemp("calib") / "ds", episodes_per_task=4, image_size=TINY.image_size
    )
    train, val = split_episodes(root, val_fraction=0.5, seed=0)
    return root, train, val


def loader(root, episodes, batch_size=32):
    ds = DemoDataset(root, chunk_size=TINY.chunk_size, episodes=episodes)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False)


def tiny_policy(root) -> AVAPolicy:
    torch.manual_seed(0)
    return AVAPolicy(TINY, stats=load_stats(root))


def stage_run(tmp_path) -> StageRun:
    return StageRun(
        stage="calibrate", root=tmp_path, logger=JsonlLogger(tmp_path / "log.jsonl", True), show_progress=False
    )


# ---------------------------------------------------------------------------- labels
def test_lookahead_labels_on_a_hand_table():
    q = torch.tensor(
        [
            [0.0, 0.01, 0.02, 0.10, 0.10, 0.10],  # improves by 0.08-0.10 within 3 steps, then flat
            [0.5, 0.4, 0.3, 0.2, 0.1, 0.0],  # only gets worse: always safe to stop
            [0.0, 0.04, 0.049, 0.05, 0.2, 0.2],
        ]
    )  # a gain of exactly delta is not "less than"
    expected = torch.tensor(
        [[False, False, False, True, True, True], [True] * 6, [False, False, False, False, True, True]]
    )
    assert torch.equal(lookahead_labels(q, lookahead=3, delta=0.05), expected)


def test_lookahead_of_one_compares_neighbours():
    q = torch.tensor([[0.0, 0.1, 0.11, 0.3]])
    assert lookahead_labels(q, lookahead=1, delta=0.05).tolist() == [[False, True, False, True]]


def test_action_error_ignores_padded_steps():
    pred = torch.zeros(2, 3, 4, 2)  # (B, K, H, A)
    target = torch.ones(2, 4, 2)
    target[:, 3] = 5.0  # a padded step with a large error must not count
    is_pad = torch.tensor([[False, False, False, True], [False, False, False, False]])
    err = action_error(pred, target, is_pad)  # (B, K)
    assert torch.allclose(err[0], torch.ones(3)) and torch.allclose(err[1], torch.full((3,), 2.0))


def test_value_quality_labels_the_critic_values(dataset):
    root, train, _ = dataset
    policy, batch = tiny_policy(root), next(iter(loader(root, train, batch_size=8)))
    by_error = collect(policy, [batch], CalibrateConfig(quality="action_error"))
    by_value = collect(policy, [batch], CalibrateConfig(quality="value"))
    assert torch.allclose(by_error.quality, -by_error.error)
    assert not torch.allclose(by_value.quality, by_error.quality)
    assert torch.equal(by_value.labels, lookahead_labels(by_value.quality, 3, 0.05))
    with pytest.raises(ValueError, match="action_error"):
        collect(policy, [batch], CalibrateConfig(quality="values"))


def test_frames_repeated_by_an_endless_loader_count_once(dataset):
    root, train, _ = dataset
    policy, batch = tiny_policy(root), next(iter(loader(root, train, batch_size=8)))
    assert len(collect(policy, [batch, batch, batch], CalibrateConfig()).z) == 8


# ---------------------------------------------------------------------------- gate training
def test_bce_separates_an_imbalanced_linear_label_set():
    torch.manual_seed(0)
    gate = AVAPolicy(TINY).model.exit_gate
    z = torch.randn(256, TINY.max_steps, TINY.latent_dim)  # (N, K, Dz)
    labels = z[..., 0] - 0.5 * z[..., 1] > 0.8  # about 1 in 4 positive
    logs = train_gate(gate, z, labels, CalibrateConfig(steps=300, batch_size=32, lr=3e-3))
    pred = gate_scores(gate, z) > 0.5
    assert logs["pos_weight"] > 2.0  # balanced: negatives outnumber positives
    for cls in (True, False):  # each class recognised, not just the majority one
        assert (pred[labels == cls] == cls).float().mean() > 0.9


# ---------------------------------------------------------------------------- the sweep's exit rule
def test_exit_depths_follow_the_rule():
    scores = torch.tensor([[0.9, 0.9, 0.9], [0.1, 0.7, 0.9], [0.1, 0.1, 0.1]])
    assert exit_depths(scores, tau=0.5, min_steps=1).tolist() == [1, 2, 3]
    assert exit_depths(scores, tau=0.5, min_steps=2).tolist() == [2, 2, 3]
    assert exit_depths(scores, tau=NEVER_EXIT_TAU, min_steps=1).tolist() == [3, 3, 3]


def test_sweep_depths_match_the_inference_loop(dataset):
    root, train, _ = dataset
    policy = tiny_policy(root)
    batch = next(iter(loader(root, train)))
    scores = gate_scores(policy.model.exit_gate, collect(policy, [batch], CalibrateConfig()).z)
    flat = scores.flatten().sort().values
    gaps = flat[1:] - flat[:-1]
    mid = len(flat) // 4 + int(gaps[len(flat) // 4 : 3 * len(flat) // 4].argmax())
    tau = float(flat[mid] + flat[mid + 1]) / 2  # a tau far from every score: no float ties
    policy.set_exit(tau=tau)
    from avavla.policy.inputs import check_observation

    _, result, _ = policy.reason(check_observation(batch, policy.config, batched=True))
    assert torch.equal(result.steps, exit_depths(scores, tau, policy.min_steps))


# ---------------------------------------------------------------------------- the stage
@torch.no_grad()
def inference_risk(policy, batches, epsilon, stride) -> float:
    """P(||a_exit - a_full||_inf > epsilon) over the executed actions of frames `stride` steps apart,
    measured through policy.reason, not the sweep's code."""
    from avavla.policy.inputs import check_observation

    exceeded, tau = [], policy.tau
    for batch in batches:
        obs = check_observation(batch, policy.config, batched=True)
        chunks = []
        for t in (tau, NEVER_EXIT_TAU):
            policy.set_exit(tau=t)
            ctx, result, _ = policy.reason(obs)
            chunks.append(policy.model.act(result.z, ctx).mean)
        policy.set_exit(tau=tau)
        n = policy.config.n_action_steps
        dev = (chunks[0][:, :n] - chunks[1][:, :n]).abs().flatten(1).amax(-1)
        exceeded.append((dev > epsilon)[torch.as_tensor(batch["frame_index"]).flatten() % stride == 0])
    return torch.cat(exceeded).float().mean().item()


def test_run_calibrate_end_to_end(dataset, tmp_path):
    root, train, val = dataset
    policy = tiny_policy(root)
    # delta and epsilon sized to the untrained tiny model, so labels are mixed and early depths risky
    cfg = CalibrateConfig(
        delta=2e-4,
        steps=30,
        batch_size=16,
        lr=3e-3,
        max_batches=4,
        log_every=10,
        risk_epsilon=0.01,
        risk_delta=0.2,
        risk_confidence=0.1,
    )
    run = stage_run(tmp_path)
    result = run_calibrate(policy, cfg, run, loader(root, train), loader(root, val))

    table = json.loads((run.dir / CALIBRATION_JSON).read_text())
    assert table["tau"] == result["tau"] and len(table["sweep"]) > len(cfg.taus)  # + score quantiles
    assert set(cfg.taus) <= {r["tau"] for r in table["sweep"]}
    assert 0.0 < table["positive_rate"]["train"] < 1.0
    saved = json.loads((run.dir / "policy" / "config.json").read_text())
    assert saved["tau"] == result["tau"] == policy.tau
    assert run.status()["done"]
    risk = inference_risk(policy, loader(root, val), cfg.risk_epsilon, cfg.risk_stride)
    assert risk <= cfg.risk_delta
    assert risk == pytest.approx(result["bound"]["empirical_risk"], abs=1e-6)
    logged = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert {"bce", "accuracy"} <= set(logged[0]) and logged[-1]["tau"] == result["tau"]


def test_finished_stage_is_loaded_not_recomputed(dataset, tmp_path):
    root, train, val = dataset
    cfg = CalibrateConfig(steps=5, batch_size=16, max_batches=1)
    first = run_calibrate(tiny_policy(root), cfg, stage_run(tmp_path), loader(root, train), loader(root, val))
    (tmp_path / "calibrate" / CALIBRATION_JSON).unlink()  # as if killed between save and the copy
    fresh = tiny_policy(root)
    again = run_calibrate(fresh, cfg, stage_run(tmp_path), [], [])  # no batches: nothing is recomputed
    assert again["tau"] == first["tau"] == fresh.tau
    assert (tmp_path / "calibrate" / CALIBRATION_JSON).exists()


def test_deviation_labels_agree_with_the_risk_event():
    """A constructed trace: a state is labelled safe exactly when exiting there passes the risk check."""
    from avavla.training.calibrate import DepthTrace, deviation, deviation_labels

    torch.manual_seed(0)
    N, K, H, A, n_exec, eps = 50, 4, 6, 2, 2, 0.1
    actions = torch.randn(N, K, H, A) * 0.1
    actions[:, :, n_exec:] += 5.0 * torch.randn(N, K, H - n_exec, A)  # never executed: must not matter
    labels = deviation_labels(actions, n_exec, eps)
    trace = DepthTrace(
        torch.zeros(N, K, 3),
        actions,
        torch.zeros(N, H, A),
        torch.zeros(N, H, dtype=torch.bool),
        torch.zeros(N, K),
        labels,
        torch.arange(N),
    )
    for k in range(1, K + 1):
        exceeded = deviation(trace, torch.full((N,), k), n_exec) > eps
        assert torch.equal(labels[:, k - 1], ~exceeded)
    assert labels[:, -1].all() and 0 < labels[:, 0].float().mean() < 1


def test_candidate_taus_reach_into_saturated_scores():
    from avavla.training.calibrate import candidate_taus

    scores = 1 - torch.rand(1000) * 1e-3  # every score in (0.999, 1]: the fixed grid has nothing there
    taus = candidate_taus((0.5, 0.9), scores, 16)
    assert {0.5, 0.9} <= set(taus) and sum(t > 0.999 for t in taus) >= 10 and taus == sorted(taus)
    assert candidate_taus((0.5,), scores, 0) == [0.5]


def test_risk_rows_keep_frames_a_stride_apart():
    from avavla.training.calibrate import DepthTrace, risk_rows

    frames = torch.tensor([0, 1, 7, 8, 16, 17, -1])
    trace = DepthTrace(*(torch.zeros(7, 1) for _ in range(6)), frames)
    assert risk_rows(trace, 8).tolist() == [0, 3, 4, 6]
    assert risk_rows(trace, 1).tolist() == list(range(7))


def test_agreement_rule_exits_where_successive_depths_agree():
    from avavla.training.calibrate import DepthTrace, agreement_depths

    # 3 samples, K = 4; executed part = the first action. Per-depth action values:
    values = torch.tensor(
        [
            [0.0, 1.0, 1.01, 1.02],  # depth 3 agrees with depth 2 -> exit at 3
            [0.0, 0.0, 5.0, 9.0],  # depth 2 agrees with 1 -> exit at 2
            [0.0, 1.0, 2.0, 3.0],
        ]
    )  # never agrees -> K
    actions = values[:, :, None, None].expand(3, 4, 2, 1).clone()
    actions[:, :, 1] += torch.randn(3, 4, 1) * 10  # the unexecuted action does not count
    trace = DepthTrace(
        torch.zeros(3, 4, 2),
        actions,
        torch.zeros(3, 2, 1),
        torch.zeros(3, 2, dtype=torch.bool),
        torch.zeros(3, 4),
        torch.ones(3, 4, dtype=torch.bool),
        torch.arange(3),
    )
    assert agreement_depths(trace, 0.05, 1, 1).tolist() == [3, 2, 4]
    assert agreement_depths(trace, 0.05, 3, 1).tolist() == [3, 4, 4]  # min_steps 3: depth 2 may not exit


# ---------------------------------------------------------------------------- closed-loop frames
def test_a_frame_without_demonstration_is_scored_against_full_depth(dataset):
    from avavla.training.calibrate import trace_batch

    root, _, val = dataset
    batch = next(iter(loader(root, val)))
    without = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    trace = trace_batch(tiny_policy(root), without, CalibrateConfig())
    assert torch.equal(trace.target, trace.actions[:, -1])
    assert trace.error[:, -1].abs().max() == 0 and trace.error[:, 0].max() > 0


def test_rollout_settings_are_checked():
    with pytest.raises(ValueError, match="no demonstration to score the look-ahead labels"):
        CalibrateConfig(frames="rollouts", label_rule="lookahead")
    CalibrateConfig(frames="rollouts", label_rule="lookahead", quality="value")  # the critic needs no demo
    with pytest.raises(ValueError, match="rollout_episodes >= 2"):
        CalibrateConfig(frames="rollouts", rollout_episodes=1)
    with pytest.raises(ValueError, match="demos"):
        CalibrateConfig(frames="rollout")


def test_calibration_seeds_are_training_seeds():
    from avavla.envs import calibration_seed, is_eval_seed
    from avavla.envs.seeding import CALIBRATION_SEED_OFFSET

    seeds = [calibration_seed(s, e) for s in range(3) for e in range(200)]
    assert not any(is_eval_seed(x) for x in seeds) and min(seeds) >= CALIBRATION_SEED_OFFSET
    assert len({calibration_seed(0, e) for e in range(1000)}) == 1000  # one run's episodes never repeat a layout
    with pytest.raises(ValueError):
        calibration_seed(0, -1)


@pytest.mark.sim
def test_rollout_frames_are_the_replanning_steps_of_each_episode(dataset):
    from avavla.envs import EnvConfig, calibration_seed
    from avavla.evaluation.evaluate import make_eval_env
    from avavla.training.calibration_frames import rollout_frames, split_by_episode

    root, _, _ = dataset
    policy = tiny_policy(root)
    policy.set_exit(tau=0.2)
    every, steps = TINY.n_action_steps, 5
    frames, summary = rollout_frames(
        policy, ["reach-v3"], 3, 7, n_envs=2, max_steps=steps, progress=False, async_=False
    )
    assert policy.tau == 0.2  # the exit rule is restored after the full-depth rollouts
    assert summary["episodes"] == 3 and summary["n_frames"] == len(frames)
    # 3 episodes over 2 envs: the second batch's spare env records nothing; replans at steps 0, 2, 4
    assert sorted(set(frames.episode.tolist())) == [0, 1, 2]
    for e in range(3):
        assert frames.frame_index[frames.episode == e].tolist() == list(range(0, steps, every))
    # episode e is the layout of calibration_seed(7, e): its first frame is that reset's image
    env = make_eval_env(EnvConfig(task="reach-v3", image_size=TINY.image_size, cameras=TINY.cameras, max_steps=steps))
    key = "observation.images.corner2"
    for e in range(3):
        obs, _ = env.reset(seed=calibration_seed(7, e))
        first = frames.obs[key][(frames.episode == e) & (frames.frame_index == 0)]
        assert np.array_equal(first[0], obs[key])
    env.close()
    train, val = split_by_episode(frames)
    assert set(train.episode.tolist()) == {0, 2} and set(val.episode.tolist()) == {1}
    batch = next(val.batches(64))
    assert batch[key].shape == (len(val), TINY.image_size, TINY.image_size, 3) and "action" not in batch
    assert batch["episode_index"].tolist() == val.episode.tolist()  # what the distillation's check split reads


@pytest.mark.sim
def test_run_calibrate_on_rollouts_end_to_end(dataset, tmp_path):
    root, _, _ = dataset
    policy = tiny_policy(root)
    cfg = CalibrateConfig(
        frames="rollouts",
        rollout_episodes=4,
        rollout_n_envs=2,
        rollout_max_steps=8,
        steps=10,
        batch_size=8,
        risk_epsilon=0.01,
        risk_stride=2,
    )
    run = stage_run(tmp_path)
    result = run_calibrate(policy, cfg, run, tasks=["reach-v3"], async_envs=False)
    table = json.loads((run.dir / CALIBRATION_JSON).read_text())
    assert table["frames"] == "rollouts" and table["rollouts"]["episodes"] == 4
    # even episodes train the gate, odd ones are the risk test's frames: 2 episodes x 4 replans each
    assert result["n_train"] == result["n_val"] == 8 == table["rollouts"]["n_val_frames"]
    assert result["n_risk_samples"] == 8  # replans at steps 0, 2, 4, 6 are all a stride of 2 apart
    assert "closed-loop rollout frames" in result["bound"]["samples"]
    assert result["full_depth"]["action_error"] == 0.0  # scored against full depth itself
    with pytest.raises(ValueError, match="needs the suite's tasks"):
        run_calibrate(tiny_policy(root), cfg, stage_run(tmp_path / "other"), tasks=[])


def test_distillation_pulls_early_depths_onto_the_starting_full_depth(dataset):
    from avavla.policy.inputs import check_observation
    from avavla.training.depth_distill import FROZEN, depth_actions, distill_depths

    root, train, _ = dataset
    policy = tiny_policy(root)
    batches = list(loader(root, train, batch_size=16))[:3]
    start = [depth_actions(policy, b, grad=False) for b in batches]
    before = torch.cat([(a - a[:, -1:]).abs().amax((-1, -2)) for a in start]).mean(0)  # (K,) from full depth
    frozen = {n: p.clone() for n, p in policy.model.named_parameters() if n.startswith(FROZEN)}
    cfg = CalibrateConfig(distill_steps=60, distill_lr=3e-3, log_every=20, distill_max_drift=1.0)
    result = distill_depths(policy, batches, cfg, seed=0)
    n_frames = sum(len(b["task"]) for b in batches)
    assert result["steps"] == 60 and result["n_frames"] + result["n_check_frames"] == n_frames
    after = torch.tensor(result["deviation"])  # against the same starting full-depth actions
    assert after[0] < 0.5 * before[0] and result["last_loss"] < result["first_loss"]
    assert all(torch.equal(p, frozen[n]) for n, p in policy.model.named_parameters() if n in frozen)
    # what inference runs (fused, gate exit at depth 1) is the distilled model, not a stale cache
    obs = check_observation(next(iter(loader(root, train, batch_size=4))), policy.config, batched=True)
    policy.set_exit(tau=-1.0)  # every score exceeds it: exit at min_steps = 1
    ctx, res, _ = policy.reason(obs)
    with torch.no_grad():
        fresh = policy.model.decode(res.z, ctx)
        direct = depth_actions(policy, next(iter(loader(root, train, batch_size=4))), grad=False)[:, 0]
    assert torch.allclose(fresh[:, : TINY.n_action_steps], direct, atol=1e-5)


def test_calibrate_with_distillation_records_it_and_keeps_the_gate_frames_apart(dataset, tmp_path):
    root, train, val = dataset
    cfg = CalibrateConfig(steps=5, batch_size=16, max_batches=2, distill_steps=4)
    result = run_calibrate(tiny_policy(root), cfg, stage_run(tmp_path), loader(root, train), loader(root, val))
    assert result["distill"]["steps"] == 4 and len(result["distill"]["deviation"]) == TINY.max_steps
    assert json.loads((tmp_path / "calibrate" / CALIBRATION_JSON).read_text())["distill"] == result["distill"]
    with pytest.raises(ValueError, match="distill_steps >= 0"):
        CalibrateConfig(distill_steps=-1)


def test_check_frames_are_whole_episodes_held_out_of_the_distillation(dataset):
    from avavla.training.depth_distill import split_check_frames

    # rollout frames: a task's episodes are even (the odd ones are the risk test's); the third of each
    # task's episodes by rank is held out, so a task with under three is distilled on, never skipped
    batch = {
        "episode_index": torch.tensor([0, 2, 4, 6, 8, 10, 4, 12, 14, 16]),
        "observation.state": torch.arange(10.0)[:, None],
        "task": ["a"] * 7 + ["b"] * 2 + ["c"],
    }
    distilled, check = split_check_frames([batch])
    assert check[0]["episode_index"].tolist() == [4, 10, 4] and check[0]["task"] == ["a"] * 3
    assert distilled[0]["episode_index"].tolist() == [0, 2, 6, 8, 12, 14, 16]
    assert distilled[0]["observation.state"].flatten().tolist() == [0.0, 1.0, 3.0, 4.0, 7.0, 8.0, 9.0]
    # a dataset's batches carry their episode too: no held-out frame shares an episode with a distilled one
    root, train, _ = dataset
    distilled, check = split_check_frames(list(loader(root, train, batch_size=16)))
    held = {int(e) for b in check for e in torch.as_tensor(b["episode_index"]).flatten()}
    kept = {int(e) for b in distilled for e in torch.as_tensor(b["episode_index"]).flatten()}
    assert held and kept and not held & kept
    # without an episode index whole batches are held out (every third); when no task has three
    # episodes, every third episode overall
    plain = [{"x": torch.zeros(2)} for _ in range(6)]
    distilled, check = split_check_frames(plain)
    assert len(distilled) == 4 and len(check) == 2
    single = [{"episode_index": torch.tensor([i]), "task": [f"t{i}"]} for i in range(3)]
    distilled, check = split_check_frames(single)
    assert [b["task"] for b in check] == [["t2"]] and len(distilled) == 2
    one = [{"episode_index": torch.tensor([5, 5]), "task": ["t", "t"]}] * 3  # one episode: by batch
    assert [len(part) for part in split_check_frames(one)] == [2, 1]
    with pytest.raises(TypeError, match="'extra'"):
        split_check_frames([{**batch, "extra": {"not": "rows"}}])


def test_distillation_returns_to_the_last_check_within_the_drift_budget(dataset):
    from avavla.training.depth_distill import depth_actions, distill_depths, split_check_frames, trained_parameters

    root, train, _ = dataset
    batches = list(loader(root, train, batch_size=16))
    policy = tiny_policy(root)
    start = [p.detach().clone() for p in trained_parameters(policy)]
    _, check = split_check_frames(batches)
    before = [depth_actions(policy, b, grad=False)[:, -1] for b in check]
    # a large step moves the full depth on the held-out episodes at once: no drift is tolerated
    cfg = CalibrateConfig(distill_steps=40, distill_lr=3e-2, distill_max_drift=0.0, distill_check_every=10)
    result = distill_depths(policy, batches, cfg, seed=0)
    assert result["checks"][0]["step"] == 0 and result["checks"][0]["drift"] == result["checks"][0]["mean_shift"] == 0.0
    assert result["checks"][-1]["drift"] > 0.0 and result["steps"] == 0 and "drift" in result["stopped"]
    assert len(result["checks"]) == 2 and result["n_check_frames"] == sum(len(b) for b in before) > 0
    assert all(torch.equal(p, s) for p, s in zip(trained_parameters(policy), start))  # the weights it started with
    after = [depth_actions(policy, b, grad=False)[:, -1] for b in check]
    assert all(torch.allclose(a, b) for a, b in zip(after, before))
    # with a budget the drift stays under, it keeps the last check's weights (here: every step)
    policy = tiny_policy(root)
    cfg = CalibrateConfig(distill_steps=20, distill_lr=1e-3, distill_max_drift=1.0, distill_check_every=10)
    result = distill_depths(policy, batches, cfg, seed=0)
    assert result["steps"] == 20 and result["stopped"] == "distill_steps reached"
    assert not all(torch.equal(p, s) for p, s in zip(trained_parameters(policy), start))
    with pytest.raises(ValueError, match="distill_max_drift"):
        CalibrateConfig(distill_max_drift=1.5)


def test_distillation_keeps_the_weights_of_the_last_check_before_the_drift_passes_its_budget(dataset, monkeypatch):
    from avavla.training import depth_distill
    from avavla.training.depth_distill import distill_depths, trained_parameters

    root, train, _ = dataset
    batches = list(loader(root, train, batch_size=16))
    policy = tiny_policy(root)
    seen = {}  # step -> the weights each check saw
    drifts = iter([0.0, 0.01, 0.02, 0.2, 0.0])  # checks at steps 0, 10, 20, 30: the one at 30 is over budget
    real_check = depth_distill._check

    def scripted(policy_, check, start, epsilon):
        seen[len(seen) * 10] = [p.detach().clone() for p in trained_parameters(policy_)]
        return {**real_check(policy_, check, start, epsilon), "drift": next(drifts)}

    monkeypatch.setattr(depth_distill, "_check", scripted)
    cfg = CalibrateConfig(distill_steps=45, distill_lr=1e-3, distill_max_drift=0.05, distill_check_every=10)
    result = distill_depths(policy, batches, cfg, seed=0)
    assert [c["step"] for c in result["checks"]] == [0, 10, 20, 30] and result["steps"] == 20
    assert "at step 30; kept step 20" in result["stopped"]
    assert all(torch.equal(p, s) for p, s in zip(trained_parameters(policy), seen[20]))
    assert not all(torch.equal(p, s) for p, s in zip(trained_parameters(policy), seen[30]))
    # no frames to check on: a drift budget cannot be kept, so it says so instead of distilling unchecked
    monkeypatch.setattr(depth_distill, "split_check_frames", lambda b: (b, []))
    with pytest.raises(ValueError, match="distill_max_drift=0.05 needs frames held out"):
        distill_depths(tiny_policy(root), batches, cfg, seed=0)
    cfg = CalibrateConfig(distill_steps=5, distill_lr=1e-3, distill_max_drift=1.0)
    assert distill_depths(tiny_policy(root), batches, cfg, seed=0)["steps"] == 5


def test_distilling_into_an_exit_adapter_leaves_the_full_depth_and_shared_weights_untouched(dataset, tmp_path):
    from avavla.training.depth_distill import depth_actions, distill_depths

    root, train, _ = dataset
    batches = list(loader(root, train, batch_size=16))[:3]
    policy = tiny_policy(root)
    shared = {n: p.detach().clone() for n, p in policy.model.named_parameters()}
    start = [depth_actions(policy, b, grad=False) for b in batches]
    before = torch.cat([(a - a[:, -1:]).abs().amax((-1, -2)) for a in start]).mean(0)
    cfg = CalibrateConfig(distill_steps=60, distill_lr=3e-3, distill_adapter=16, distill_check_every=20)
    result = distill_depths(policy, batches, cfg, seed=0)
    assert result["steps"] == 60 and result["adapter"] == 16 and policy.config.exit_adapter_hidden == 16
    assert all(c["drift"] == c["mean_shift"] == 0.0 for c in result["checks"])  # the full depth cannot move
    after = torch.tensor(result["deviation"])
    assert after[0] < 0.5 * before[0] and after[-1] < 1e-6  # float noise of a rebuilt inference cache, no more
    assert all(torch.equal(p, shared[n]) for n, p in policy.model.named_parameters() if n in shared)
    for b, a in zip(batches, start):
        assert torch.allclose(depth_actions(policy, b, grad=False)[:, -1], a[:, -1], atol=1e-6, rtol=0)
    policy.save_pretrained(tmp_path / "p")  # the adapter is part of the saved policy
    loaded = AVAPolicy.from_pretrained(tmp_path / "p")
    a, b = (depth_actions(p, batches[0], grad=False) for p in (loaded, policy))
    assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="distill_adapter=8"):
        CalibrateConfig(distill_adapter=8)  # without distillation steps there is nothing to train it


def test_a_finished_stage_4_with_an_exit_adapter_loads_back_into_a_policy_without_one(dataset, tmp_path):
    from avavla.training.depth_distill import depth_actions

    root, train, val = dataset
    cfg = CalibrateConfig(steps=5, batch_size=16, max_batches=2, distill_steps=4, distill_adapter=8)
    policy = tiny_policy(root)
    run_calibrate(policy, cfg, stage_run(tmp_path), loader(root, train), loader(root, val))
    assert all(p.grad is None for p in policy.model.parameters())  # nothing left accumulated
    again = tiny_policy(root)  # the Stage 3 policy a resumed run starts from: no adapter yet
    run_calibrate(again, cfg, stage_run(tmp_path), loader(root, train), loader(root, val))
    assert again.config.exit_adapter_hidden == 8 and again.model.cfg is again.config
    batch = next(iter(loader(root, train, batch_size=4)))
    assert torch.equal(depth_actions(again, batch, grad=False), depth_actions(policy, batch, grad=False))
    with pytest.raises(ValueError, match="drop 'latent' from history"):
        AVAConfig.preset("tiny", exit_adapter_hidden=8, history=("latent",))
