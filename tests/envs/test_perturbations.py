import gymnasium as gym
import numpy as np
import pytest

from avavla.envs import PERTURBATIONS, EnvConfig, MetaWorldEnv, PerturbationSpec, make_env, make_perturbation
from avavla.envs.perturbations import EMBODIMENT_PROXIES, ROBUSTNESS, cache_key, object_bodies, spec_text

pytestmark = pytest.mark.sim

IMG = "observation.images.corner2"
VISUAL = ["lighting", "texture", "camera_pose"]
PHYSICAL_FIELDS = [
    ("object_mass", "body_mass"),
    ("joint_friction", "dof_frictionloss"),
    ("joint_friction", "dof_damping"),
]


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


def test_texture_grows_with_severity_and_leaves_material_geoms_to_their_material(base):
    clean = base.reset(seed=0)[0][IMG].astype(int)
    change = {}
    for severity in (0.1, 3):
        env, obs = _first_obs("texture", severity)
        change[severity] = np.abs(obs[IMG].astype(int) - clean).mean()
        model = env.unwrapped.model
        with_material = model.geom_matid >= 0
        # a geom whose rgba leaves MuJoCo's default is drawn in that rgba, not its material's colour
        np.testing.assert_array_equal(model.geom_rgba[with_material], base.model.geom_rgba[with_material])
    assert change[0.1] < 1.0 < change[3]  # revision 1 repainted every material geom grey at any severity


@pytest.mark.parametrize("name, field", PHYSICAL_FIELDS)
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


@pytest.mark.parametrize("severity", [1, 3, 5])
def test_objects_get_heavier_and_joints_stiffer_by_the_stated_factors(base, severity):
    jitter = 1 + 0.05 * severity
    heavy, _ = _first_obs("object_mass", severity)
    ids = object_bodies(base.model)
    mass = heavy.unwrapped.model.body_mass[ids] / base.model.body_mass[ids]
    assert np.all(mass >= (1 + severity) ** 2 / jitter - 1e-9) and np.all(mass <= (1 + severity) ** 2 * jitter + 1e-9)
    np.testing.assert_allclose(
        heavy.unwrapped.model.body_inertia[ids] / base.model.body_inertia[ids], mass[:, None].repeat(3, 1)
    )
    stiff, _ = _first_obs("joint_friction", severity)
    damped = base.model.dof_damping > 0  # hinge and slide joints (the free joints of objects have none)
    ratio = stiff.unwrapped.model.dof_damping[damped] / base.model.dof_damping[damped]
    assert np.all(ratio >= (1 + severity) / jitter - 1e-9) and np.all(ratio <= (1 + severity) * jitter + 1e-9)
    assert np.ptp(ratio) > 0  # each joint draws its own factor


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
    noise = make_perturbation(Recorder(length=10_000), "action_noise=2")  # std 0.15 * 2, before clipping
    noise.reset(seed=0)
    for _ in range(2_000):
        noise.step(np.zeros(4))
    assert np.std(noise.unwrapped.actions) == pytest.approx(0.3, rel=0.05)


def test_a_redefined_perturbation_gets_new_cache_keys_and_says_so_in_results():
    assert cache_key("lighting", 3.0) == ["lighting", 3.0]  # first definitions keep the keys they had
    for name in ("texture", "object_mass", "joint_friction", "action_noise"):  # redefined: revision 2
        assert PERTURBATIONS[name].revision == 2
        assert cache_key(name, 3.0) == [name, 3.0, 2]
    assert spec_text("object_mass=3") == "object_mass=3:0 (revision 2)"
    assert spec_text(PerturbationSpec("lighting", 1.5, 7)) == "lighting=1.5:7"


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
    assert ROBUSTNESS == (
        "lighting",
        "texture",
        "camera_pose",
        "object_mass",
        "joint_friction",
        "action_noise",
        "observation_delay",
    )
    assert set(PERTURBATIONS) == {*ROBUSTNESS, *EMBODIMENT_PROXIES}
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


class Recorder(gym.Env):
    """A stand-in env that records the actions it receives and ends after `length` steps."""

    observation_space, action_space = gym.spaces.Box(-1, 1, (1,)), gym.spaces.Box(-1, 1, (4,))

    def __init__(self, length: int = 100):
        self.actions, self.length = [], length

    def reset(self, *, seed=None, options=None):
        return np.zeros(1), {}

    def step(self, action):
        self.actions.append(np.asarray(action, float).copy())
        return np.zeros(1), 1.0, False, len(self.actions) >= self.length, {}


@pytest.mark.parametrize("severity", [0, 3])
def test_embodiment_proxies_change_how_actions_reach_the_arm(severity):
    action = np.array([0.5, 0.0, 0.4, -1.0])
    got = {}
    for name in EMBODIMENT_PROXIES:
        env = make_perturbation(Recorder(), f"{name}={severity}")
        env.reset(seed=0)
        _, reward, *_ = env.step(action)
        got[name] = (np.stack(env.unwrapped.actions), reward)
    gain, rotation, rate = got["action_gain"][0], got["action_rotation"][0], got["control_rate"]
    np.testing.assert_allclose(gain[0], [0.5 * (1 - 0.1 * severity), 0.0, 0.4 * (1 - 0.1 * severity), -1.0])
    angle = np.deg2rad(6.0 * severity)
    np.testing.assert_allclose(rotation[0], [0.5 * np.cos(angle), 0.5 * np.sin(angle), 0.4, -1.0], atol=1e-12)
    assert len(rate[0]) == 1 + severity and rate[1] == 1 + severity  # held, rewards of the held steps summed


def test_control_rate_stops_at_the_episode_end():
    env = make_perturbation(Recorder(length=2), "control_rate=4")
    env.reset(seed=0)
    *_, truncated, _ = env.step(np.zeros(4))
    assert truncated and len(env.unwrapped.actions) == 2
