import gymnasium as gym
import numpy as np
import pytest

from avavla.envs import EnvConfig, make_vector_env

pytestmark = pytest.mark.sim

IMG = "observation.images.corner2"


def test_async_spawn_matches_sync():
    cfgs = [EnvConfig(task="reach", image_size=32), EnvConfig(task="push", image_size=32)]
    venvs = [make_vector_env(cfgs, async_=True), make_vector_env(cfgs, async_=False)]
    assert isinstance(venvs[0], gym.vector.AsyncVectorEnv) and isinstance(venvs[1], gym.vector.SyncVectorEnv)
    results = []
    for venv in venvs:
        obs, info = venv.reset(seed=[3, 4])
        obs, *_, info = venv.step(np.zeros((2, 4), np.float32))
        results.append((obs, info))
        venv.close()
    (a, ia), (b, ib) = results
    assert a[IMG].shape == (2, 32, 32, 3) and a["observation.state"].shape == (2, 4)
    assert list(ia["task"]) == ["reach the goal position", "push the puck to the goal"]
    assert ia["privileged"]["full_state"].shape == (2, 39)
    np.testing.assert_array_equal(a[IMG], b[IMG])
    np.testing.assert_array_equal(ia["privileged"]["full_state"], ib["privileged"]["full_state"])


def test_task_names_cycle_to_n_envs():
    venv = make_vector_env(["reach-v3", "push"], n_envs=3, async_=False)
    assert venv.num_envs == 3
    assert list(venv.call("task")) == ["reach-v3", "push-v3", "reach-v3"]
    venv.close()


@pytest.mark.parametrize("bad, match", [([], "at least one"), ("reach", "n_envs")])
def test_bad_arguments(bad, match):
    with pytest.raises(ValueError, match=match):
        make_vector_env(bad, n_envs=0 if bad == "reach" else None)
