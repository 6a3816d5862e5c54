"""A real, small collection with the simulator: scripted experts, rendering, spawn workers, labels."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from avavla.data import DemoDataset, load_meta, load_stats  # noqa: E402
from avavla.data.collect import CollectConfig, collect  # noqa: E402
from avavla.data.features import PHASES  # noqa: E402


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "ds"
    cfg = CollectConfig(
        suite="pick-place,drawer-close", episodes_per_task=2, out=str(out), workers=2, image_size=32, max_steps=200
    )
    return collect(cfg)


@pytest.mark.sim
def test_kept_episodes_succeed_and_labels_are_sane(sim_root):
    meta = load_meta(sim_root)
    assert meta.info["total_episodes"] == 4 and meta.info["collection"]["total_failed_attempts"] >= 0
    assert len(meta.tasks) == 2 and all(meta.tasks)  # instruction strings from the env
    assert all(s < 10_000 for s in meta.episodes["seed"])
    ds = DemoDataset(sim_root, chunk_size=4, image_size=32, state_dim=4, action_dim=4)
    a = ds.arrays
    for ep in meta.episodes["episode_index"]:
        sl = ds.episode_slice(int(ep))
        assert a["next.success"][sl][-1] and a["next.done"][sl][-1] and not a["next.done"][sl][:-1].any()
        progress = a["label.progress"][sl]
        assert progress[0] == 0.0 and progress[-1] == 1.0 and (np.diff(progress) > 0).all()
        assert (np.diff(a["label.phase"][sl]) >= 0).all() and a["label.phase"][sl].max() < len(PHASES)
        np.testing.assert_array_equal(a["label.ee_pos"][sl], a["observation.state"][sl][:, :3])
        np.testing.assert_array_equal(a["label.full_state"][sl][:, 4:7], a["label.obj_pos"][sl])
        assert np.abs(a["action"][sl]).max() <= 1.0
    pick = ds.episode_slice(0)
    assert set(np.unique(a["label.phase"][pick])) >= {0, 1, 2}  # pick-place reaches, grasps, moves
    img = a["observation.images.corner2"]
    assert img.shape[1:] == (32, 32, 3) and img.std() > 5  # rendered, not blank
    assert set(load_stats(sim_root)) >= {"observation.state", "action", "observation.images.corner2"}


@pytest.mark.sim
def test_hold_steps_record_the_expert_after_success():
    from avavla.data.expert import make_expert, run_expert_episode
    from avavla.envs import EnvConfig, make_env

    expert = make_expert("reach-v3")
    ends = make_env(EnvConfig(task="reach-v3", cameras=(), max_steps=200))
    short, ok = run_expert_episode(ends, expert, seed=3, max_steps=200)
    assert ok and short.frames["next.success"][-1] and not short.frames["next.success"][:-1].any()
    keeps = make_env(EnvConfig(task="reach-v3", cameras=(), max_steps=200, terminate_on_success=False))
    held, ok = run_expert_episode(keeps, expert, seed=3, max_steps=200, hold_steps=7)
    assert ok and held.length == short.length + 7
    np.testing.assert_array_equal(held.frames["action"][: short.length], short.frames["action"])  # same start
    assert held.frames["next.success"][short.length - 1 :].all()  # the expert stays at the goal
    assert held.frames["next.done"][-1] and not held.frames["next.done"][:-1].any()
    hand, goal = held.frames["observation.state"][-1, :3], held.frames["label.goal_pos"][-1]
    final_gap = np.linalg.norm(hand - goal)
    assert final_gap < np.linalg.norm(short.frames["observation.state"][-1, :3] - goal)  # closer than at success
    with pytest.raises(ValueError, match="hold_steps=-1"):
        CollectConfig(suite="reach", out="x", hold_steps=-1)


@pytest.mark.sim
def test_action_noise_executes_noisy_actions_and_records_the_experts_labels():
    from avavla.data.expert import make_expert, run_expert_episode
    from avavla.envs import EnvConfig, make_env

    env = make_env(EnvConfig(task="reach-v3", cameras=(), max_steps=300))
    clean, _ = run_expert_episode(env, make_expert("reach-v3"), seed=3, max_steps=300)
    noisy, ok = run_expert_episode(env, make_expert("reach-v3"), seed=3, max_steps=300, action_noise=0.5)
    again, _ = run_expert_episode(env, make_expert("reach-v3"), seed=3, max_steps=300, action_noise=0.5)
    assert ok and noisy.frames["next.success"][-1]  # the expert still gets there
    np.testing.assert_array_equal(noisy.frames["action"], again.frames["action"])  # noise drawn from the seed
    assert not np.array_equal(noisy.frames["observation.state"][1:6], clean.frames["observation.state"][1:6])
    # every recorded label is what the expert asks in the (perturbed) state it was in, not the executed action
    expert = make_expert("reach-v3")
    relabel = np.stack([np.clip(expert.get_action(s), -1, 1) for s in noisy.frames["label.full_state"]])
    np.testing.assert_allclose(noisy.frames["action"], relabel, atol=1e-6)
    executed = np.diff(noisy.frames["observation.state"][:, :3], axis=0)  # the hand moved off the labels' path
    assert np.abs(executed / 0.01 - noisy.frames["action"][:-1, :3]).mean() > 0.1
    with pytest.raises(ValueError, match="action_noise=1.5"):
        CollectConfig(suite="reach", out="x", action_noise=1.5)
