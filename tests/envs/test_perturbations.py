import numpy as np
import pytest

from avavla.envs import PERTURBATIONS, EnvConfig, MetaWorldEnv, PerturbationSpec, make_env, make_perturbation
from avavla.envs.perturbations import object_bodies

pytestmark = pytest.mark.sim

IMG = "observation.images.corner2"
VISUAL = ["lighting", "texture", "camera_pose"]
PHYSICAL = {"object_mass": "body_mass", "joint_friction": "dof_frictionloss"}


@pytest.fixture(scope="module")
def base():
    env = MetaWorldEnv(EnvConfig(task="drawer-open", image_size=32))
    yield env
    env.close()


def _first_obs(name, severity, seed=0):
    env = make_env(EnvConfig(task="drawer-open", image_size=32, perturbations=(f"{name}={severity}",)))
    return env, env.reset(seed=seed)[0]


@pytest.mark.parametrize("name", VISUAL)
def test_visual_changes_pixels_and_severity_zero_does_not(base, name):
    clean = base.reset(seed=0)[0][IMG]
    _, off = _first_obs(name, 0)
    _, on = _first_obs(name, 3)
    np.testing.assert_array_equal(off[IMG], clean)
    assert np.abs(on[IMG].astype(int) - clean).mean() > 1.0


@pytest.mark.parametrize("name, field", PHYSICAL.items())
def test_physical_changes_model_and_severity_zero_does_not(base, name, field):
    nominal = getattr(base.model, field).copy()
    off, _ = _first_obs(name, 0)
    np.testing.assert_array_equal(getattr(off.unwrapped.model, field), nominal)
    on, _ = _first_obs(name, 3)
    changed = getattr(on.unwrapped.model, field).copy()
    assert not np.array_equal(changed, nominal)
    on.reset(seed=0)  # same episode seed: same draw, applied to nominal values (no accumulation)
    np.testing.assert_array_equal(getattr(on.unwrapped.model, field), changed)


def test_object_mass_only_touches_objects(base):
    env, _ = _first_obs("object_mass", 4)
    ids = object_bodies(base.model)
    assert len(ids) > 0
    mask = np.zeros(base.model.nbody, bool)
    mask[ids] = True
    np.testing.assert_array_equal(env.unwrapped.model.body_mass[~mask], base.model.body_mass[~mask])


def test_episode_seed_reproduces_the_perturbation():
    a, obs_a = _first_obs("lighting", 4, seed=7)
    b, obs_b = _first_obs("lighting", 4, seed=7)
    _, obs_c = _first_obs("lighting", 4, seed=8)
    np.testing.assert_array_equal(obs_a[IMG], obs_b[IMG])
    assert not np.array_equal(obs_a[IMG], obs_c[IMG])


def test_action_noise_changes_actions():
    off = make_perturbation(MetaWorldEnv(EnvConfig(task="reach", cameras=())), "action_noise=0")
    on = make_perturbation(MetaWorldEnv(EnvConfig(task="reach", cameras=())), "action_noise=2")
    action = np.full(4, 0.2)
    for env in (off, on):
        env.reset(seed=0)
        env.step(action)
    np.testing.assert_array_equal(off.last_action, action)
    assert not np.allclose(on.last_action, action)
    assert np.all(np.abs(on.last_action) <= 1.0)


@pytest.mark.parametrize("delay", [0, 2])
def test_observation_delay_returns_older_frame(delay):
    clean = MetaWorldEnv(EnvConfig(task="reach", cameras=()))
    delayed = make_perturbation(MetaWorldEnv(EnvConfig(task="reach", cameras=())), f"observation_delay={delay}")
    states = [clean.reset(seed=0)[0]["observation.state"]]
    got = [delayed.reset(seed=0)[0]["observation.state"]]
    for _ in range(4):
        states.append(clean.step(np.array([1.0, 0, 0, 0]))[0]["observation.state"])
        got.append(delayed.step(np.array([1.0, 0, 0, 0]))[0]["observation.state"])
    for t in range(5):
        np.testing.assert_array_equal(got[t], states[max(0, t - delay)])


def test_registry_and_bad_input():
    assert set(PERTURBATIONS) == {"lighting", "texture", "camera_pose", "object_mass", "joint_friction",
                                  "action_noise", "observation_delay"}
    env = MetaWorldEnv(EnvConfig(task="reach", cameras=()))
    with pytest.raises(ValueError, match="did you mean 'lighting'"):
        make_perturbation(env, "lightning=1")
    with pytest.raises(ValueError, match=r"severity must be in \[0, 5\], got -1"):
        make_perturbation(env, PerturbationSpec("lighting", -1))
    with pytest.raises(ValueError, match="name=severity"):
        PerturbationSpec.parse("lighting=strong")
    assert PerturbationSpec.parse("texture=2.5:7") == PerturbationSpec("texture", 2.5, 7)


def test_model_perturbation_follows_set_task():
    env = make_env(EnvConfig(task="reach", cameras=(), perturbations=("object_mass=3",)))
    env.reset(seed=0)
    env.unwrapped.set_task("drawer-open")
    env.reset(seed=0)
    fresh = MetaWorldEnv(EnvConfig(task="drawer-open", cameras=()))
    ids = object_bodies(fresh.model)
    assert not np.array_equal(env.unwrapped.model.body_mass[ids], fresh.model.body_mass[ids])
