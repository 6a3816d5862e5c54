import json

import pytest

from avavla.envs import EVAL_SEED_OFFSET, EnvConfig
from avavla.evaluation import ExpertPolicy, RandomPolicy, evaluate, summarise

STATE_ONLY = EnvConfig(cameras=())  # no rendering: the experts read privileged state


def test_summarise_is_unweighted_over_groups():
    per_task = {
        "reach-v3": {"successes": [True, True], "n_episodes": 2},  # easy: 100%
        "push-v3": {"successes": [True, False, False, False], "n_episodes": 4},  # hard: 25%
    }
    per_group, overall = summarise(per_task)
    assert per_group == {"easy": {"n_episodes": 2, "pc_success": 100.0}, "hard": {"n_episodes": 4, "pc_success": 25.0}}
    assert overall["pc_success"] == pytest.approx(50.0)
    assert overall["pc_success_group_mean"] == pytest.approx(62.5)


@pytest.mark.sim
def test_expert_mt10_state_only():
    info = evaluate(ExpertPolicy(), "mt10", episodes_per_task=3, n_envs=3, env_cfg=STATE_ONLY, async_=False,
                    progress=False)
    assert info["overall"]["pc_success"] >= 95.0, info["per_task"]


@pytest.mark.sim
@pytest.mark.slow
def test_expert_mt10_rendered_async():
    info = evaluate(ExpertPolicy(), "mt10", episodes_per_task=10, n_envs=2, env_cfg=EnvConfig(),
                    progress=False)
    assert info["overall"]["pc_success"] >= 95.0, info["per_task"]


@pytest.mark.sim
def test_random_near_zero_and_eval_info_written(tmp_path):
    info = evaluate(RandomPolicy(), "push,drawer-open", episodes_per_task=2, n_envs=2, max_steps=40,
                    out_dir=tmp_path, n_videos=2, env_cfg=EnvConfig(image_size=32), progress=False)
    assert info["overall"]["pc_success"] <= 20.0
    saved = json.loads((tmp_path / "eval_info.json").read_text())
    task = saved["per_task"]["push-v3"]
    assert {"pc_success", "n_episodes", "successes", "seeds", "episode_lengths"} <= set(task)
    assert task["n_episodes"] == 2 and len(task["successes"]) == 2
    assert min(task["seeds"]) >= EVAL_SEED_OFFSET
    assert set(saved["per_group"]) == {"hard", "easy"}
    assert {"pc_success", "n_episodes", "eval_s"} <= set(saved["overall"])
    videos = sorted(p.name for p in (tmp_path / "videos").glob("*.mp4"))
    assert videos == ["drawer-open-v3_ep000_failure.mp4", "push-v3_ep000_failure.mp4"]


@pytest.mark.sim
def test_finished_envs_are_masked():
    class CountingExpert(ExpertPolicy):
        def select_action(self, obs):
            self.batch_sizes = getattr(self, "batch_sizes", []) + [len(obs["task"])]
            return super().select_action(obs)

    policy = CountingExpert()
    info = evaluate(policy, "reach", episodes_per_task=3, n_envs=2, env_cfg=STATE_ONLY, async_=False, progress=False)
    lengths = info["per_task"]["reach-v3"]["episode_lengths"]
    assert info["per_task"]["reach-v3"]["successes"] == [True] * 3
    assert all(0 < n < 500 for n in lengths)  # each episode stopped at its own success
    assert set(policy.batch_sizes) == {2}


@pytest.mark.parametrize("kwargs, match", [({"episodes_per_task": 0}, "episodes_per_task"),
                                           ({"suite": "mt11"}, "did you mean"),
                                           ({"n_videos": 1}, "video_dir")])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate(RandomPolicy(), **{"suite": "reach", **kwargs})
