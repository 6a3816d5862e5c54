"""Robustness perturbations (the paper's LIBERO+ dimensions) and embodiment proxies as gymnasium wrappers.

Each wrapper takes a `severity` in [0, MAX_SEVERITY] (0 changes nothing; magnitudes grow
with it, as each class states) and a `seed`. Random draws are made once per episode at reset, from an RNG keyed
by (perturbation seed, episode seed), so an evaluation episode sees the same perturbation
every time it is rerun. Model edits are applied to nominal values captured from the live
model, so they never accumulate across episodes, and are redone when `set_task` swaps the model.
"""

from __future__ import annotations

import abc
import operator
from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from avavla.utils.names import lookup

MAX_SEVERITY = 5


@dataclass(frozen=True)
class PerturbationSpec:
    """One perturbation to apply: registry name, strength and its own seed."""

    name: str  # key of PERTURBATIONS
    severity: float = 1.0  # 0 = off, MAX_SEVERITY = strongest
    seed: int = 0  # seeds the per-episode draws together with the episode seed

    @classmethod
    def parse(cls, text: str) -> PerturbationSpec:
        """'lighting=2' or 'lighting=2:7' (severity 2, seed 7) or just 'lighting' (severity 1)."""
        name, _, rest = text.partition("=")
        severity, _, seed = rest.partition(":")
        try:
            return cls(name.strip(), float(severity or 1.0), int(seed or 0))
        except ValueError:
            raise ValueError(f"perturbation must look like 'name=severity[:seed]', got {text!r}") from None


class Perturbation(gym.Wrapper):
    """Base: validates severity, owns the per-episode RNG, calls `_perturb` before each reset."""

    revision = 1  # raised whenever what a severity means changes, so cached results of the old meaning go stale

    def __init__(self, env: gym.Env, severity: float = 1.0, seed: int = 0):
        super().__init__(env)
        if not isinstance(severity, (int, float)) or not 0 <= severity <= MAX_SEVERITY:
            raise ValueError(f"{type(self).__name__} severity must be in [0, {MAX_SEVERITY}], got {severity!r}")
        self.severity = float(severity)
        self.perturb_seed = int(seed)
        self._rng = np.random.default_rng(self.perturb_seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng([self.perturb_seed, int(seed)])
        if self.severity > 0:
            self._perturb(self._rng)
        return self.env.reset(seed=seed, options=options)

    def _perturb(self, rng: np.random.Generator) -> None:
        """Change the world for the next episode (default: nothing; step-level wrappers override step)."""


class ModelPerturbation(Perturbation, abc.ABC):
    """Edits arrays of the live MjModel relative to nominal values captured on first sight."""

    fields: tuple[str, ...] = ()  # attribute paths on MjModel, e.g. "vis.headlight.diffuse"

    def _perturb(self, rng: np.random.Generator) -> None:
        model = self.env.get_wrapper_attr("model")
        if getattr(self, "_model", None) is not model:
            self._model = model
            self._nominal = {f: operator.attrgetter(f)(model).copy() for f in self.fields}
        arrays = {f: operator.attrgetter(f)(model) for f in self.fields}  # live views
        for f, arr in arrays.items():
            arr[...] = self._nominal[f]
        self._edit(model, arrays, rng)

    @abc.abstractmethod
    def _edit(self, model, arrays: dict[str, np.ndarray], rng: np.random.Generator) -> None:
        """Write the perturbed values into `arrays` (live views, reset to nominal just before)."""


# --- visual --------------------------------------------------------------------------------
class LightingPerturbation(ModelPerturbation):
    """Brightness x exp(+-0.25*severity) and a colour tint of +-6%*severity on every light."""

    fields = ("light_diffuse", "light_ambient", "vis.headlight.diffuse", "vis.headlight.ambient")

    def _edit(self, model, arrays, rng):
        gain = np.exp(rng.uniform(-1, 1) * 0.25 * self.severity)
        tint = 1 + rng.uniform(-1, 1, 3) * 0.06 * self.severity  # (3,) rgb
        for arr in arrays.values():
            arr[...] = np.clip(arr * gain * tint, 0.0, 1.0)


class TexturePerturbation(ModelPerturbation):
    """Recolours every material (textures are multiplied by it) and every geom without one: +-15%*severity per
    channel.

    MuJoCo draws a geom that has a material in the material's colour only while the geom's own rgba is exactly
    the default (0.5, 0.5, 0.5, 1): revision 1 jittered those rgbas too, so any severity above 0 repainted the
    table, walls and floor in flat 50% grey (a mean pixel change of ~40 of 255 already at severity 0.5, against
    ~7 for lighting 3). Revision 2 leaves a material's geoms to their material."""

    fields = ("mat_rgba", "geom_rgba")
    revision = 2

    def _edit(self, model, arrays, rng):
        bare = np.flatnonzero(model.geom_matid < 0)  # geoms coloured by their own rgba
        for arr, rows in ((arrays["mat_rgba"], np.arange(model.nmat)), (arrays["geom_rgba"], bare)):
            jitter = 1 + rng.uniform(-1, 1, (len(rows), 3)) * 0.15 * self.severity  # (n, 3)
            arr[rows, :3] = np.clip(arr[rows, :3] * jitter, 0.0, 1.0)


class CameraPosePerturbation(ModelPerturbation):
    """Moves every camera by up to 2 cm*severity and turns it by up to 2 degrees*severity."""

    fields = ("cam_pos", "cam_quat")

    def _edit(self, model, arrays, rng):
        import mujoco

        n = model.ncam
        arrays["cam_pos"][...] += rng.uniform(-1, 1, (n, 3)) * 0.02 * self.severity
        for i in range(n):
            axis = rng.normal(size=3)
            turn = np.zeros(4)
            mujoco.mju_axisAngle2Quat(turn, axis / np.linalg.norm(axis), np.deg2rad(2.0 * self.severity))
            out = np.zeros(4)
            mujoco.mju_mulQuat(out, arrays["cam_quat"][i].copy(), turn)
            arrays["cam_quat"][i] = out


# --- physical ------------------------------------------------------------------------------
def _object_ids(env: gym.Env, model) -> np.ndarray:
    """The env's own list of movable objects when it has one (LIBERO), else Meta-World's rule."""
    try:
        return env.get_wrapper_attr("object_bodies")()
    except AttributeError:
        return object_bodies(model)


def object_bodies(model) -> np.ndarray:
    """Ids of movable scene objects: bodies with mass outside the robot, table and world trees."""
    fixed_roots = {0, model.body_rootid[model.body("hand").id], model.body_rootid[model.body("tablelink").id]}
    return np.array(
        [b for b in range(model.nbody) if model.body_rootid[b] not in fixed_roots and model.body_mass[b] > 0],
        dtype=int,
    )


def _jitter(rng: np.random.Generator, n: int, severity: float) -> np.ndarray:
    """(n,) log-uniform factors in [1/(1+0.05s), 1+0.05s]: per-item variety that vanishes with the severity."""
    return np.exp(rng.uniform(-1, 1, n) * np.log1p(0.05 * severity))


class ObjectMassPerturbation(ModelPerturbation):
    """Makes objects heavier: mass and inertia x (1+s)^2, times a log-uniform draw in [1/(1+0.05s), 1+0.05s]
    per object.

    Meta-World's arm is moved by a mocap weld, so lighter objects and up to 3.5x heavier ones (revision 1's
    range) change nothing; from ~10x a grasped or pushed object slips (at 16x the scripted experts fall from
    49 to 43 of 50 MT10 episodes, peg-insert-side to 0 of 5)."""

    fields = ("body_mass", "body_inertia")
    revision = 2

    def _edit(self, model, arrays, rng):
        ids = _object_ids(self.env, model)
        scale = (1 + self.severity) ** 2 * _jitter(rng, len(ids), self.severity)  # (n_obj,)
        arrays["body_mass"][ids] *= scale
        arrays["body_inertia"][ids] *= scale[:, None]


class JointFrictionPerturbation(ModelPerturbation):
    """Joint friction of every hinge and slide joint (arm, fingers, doors, drawers, windows): viscous damping
    x (1+s), times a log-uniform draw in [1/(1+0.05s), 1+0.05s] per joint, plus dry friction of 0.05*s
    (x U[0.5, 1.5]).

    Dry friction alone (revision 1) changes nothing up to frictionloss 20: the mocap weld drags the arm and
    the objects' joints through it. Damping slows the arm and the gripper's closing, which matters: at 3x
    the scripted experts fall from 49 to 43 of 50 MT10 episodes."""

    fields = ("dof_frictionloss", "dof_damping")
    revision = 2

    def _edit(self, model, arrays, rng):
        import mujoco

        hinge_slide = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
        dofs = np.array([model.jnt_dofadr[j] for j in range(model.njnt) if model.jnt_type[j] in hinge_slide])
        arrays["dof_damping"][dofs] *= (1 + self.severity) * _jitter(rng, len(dofs), self.severity)
        arrays["dof_frictionloss"][dofs] += 0.05 * self.severity * rng.uniform(0.5, 1.5, len(dofs))


# --- action and observation ------------------------------------------------------------------
def validate_action(env: gym.Env, action) -> np.ndarray:
    """The wrapped env's own action check when it has one (LIBERO: 7-d), else Meta-World's (4-d)."""
    try:
        check = env.get_wrapper_attr("validate_action")
    except AttributeError:
        from avavla.envs.metaworld_env import validate_action as check
    return check(action)


class ActionNoisePerturbation(Perturbation):
    """Adds N(0, (0.15*severity)^2) to each action component, clipped back to [-1, 1] (revision 1: 0.05*severity,
    which closed-loop policies absorb: MT10 BC 89% at its maximum against 92% clean)."""

    revision = 2

    def step(self, action):
        action = validate_action(self.env, action)
        if self.severity > 0:
            action = np.clip(action + self._rng.normal(0, 0.15 * self.severity, action.shape), -1.0, 1.0)
        self.last_action = action  # what the simulator received
        return self.env.step(action)


class ObservationDelayPerturbation(Perturbation):
    """Returns the observation from round(severity) steps ago (the reset frame until enough exist)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = super().reset(seed=seed, options=options)
        self._frames = deque([obs] * (round(self.severity) + 1), maxlen=round(self.severity) + 1)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._frames.append(obs)
        return self._frames[0], reward, terminated, truncated, info


# --- embodiment proxies (`avavla experiment transfer`) ----------------------------------------------
# The paper transfers zero-shot from a Franka to an xArm7. Meta-World has one arm, so the transfer
# experiment changes how the policy's actions reach it instead: a stated proxy for another embodiment's
# kinematics and controller, not a second robot.
class ActionGainPerturbation(Perturbation):
    """Scales the xyz displacement by 1 - 0.1*severity (a weaker or differently geared arm); grip unchanged."""

    def step(self, action):
        action = validate_action(self.env, action).copy()
        action[:3] *= 1.0 - 0.1 * self.severity
        return self.env.step(action)


class ActionRotationPerturbation(Perturbation):
    """Rotates the xy displacement by 6 degrees*severity about the vertical (a base mounted at another yaw)."""

    def step(self, action):
        action = validate_action(self.env, action).copy()
        c, s = np.cos(np.deg2rad(6.0 * self.severity)), np.sin(np.deg2rad(6.0 * self.severity))
        x, y = action[0], action[1]
        action[0], action[1] = c * x - s * y, s * x + c * y
        return self.env.step(np.clip(action, -1.0, 1.0))


class ControlRatePerturbation(Perturbation):
    """Holds each action for 1 + round(severity) simulator steps (a controller at 1/(1+s) of the rate trained
    on); reward and success are those of the held steps, and the episode keeps its simulator-step limit."""

    def step(self, action):
        total = 0.0
        for _ in range(1 + round(self.severity)):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += reward
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


EMBODIMENT_PROXIES = ("action_gain", "action_rotation", "control_rate")

PERTURBATIONS: dict[str, type[Perturbation]] = {
    "lighting": LightingPerturbation,
    "texture": TexturePerturbation,
    "camera_pose": CameraPosePerturbation,
    "object_mass": ObjectMassPerturbation,
    "joint_friction": JointFrictionPerturbation,
    "action_noise": ActionNoisePerturbation,
    "observation_delay": ObservationDelayPerturbation,
    "action_gain": ActionGainPerturbation,
    "action_rotation": ActionRotationPerturbation,
    "control_rate": ControlRatePerturbation,
}
ROBUSTNESS = tuple(k for k in PERTURBATIONS if k not in EMBODIMENT_PROXIES)  # the paper's 7 LIBERO+ dimensions


def make_perturbation(env: gym.Env, spec: PerturbationSpec | str) -> Perturbation:
    """Wrap `env` in the perturbation `spec` names (a spec or a 'name=severity[:seed]' string)."""
    if isinstance(spec, str):
        spec = PerturbationSpec.parse(spec)
    return lookup("perturbation", spec.name, PERTURBATIONS)(env, spec.severity, spec.seed)


def revision(name: str) -> int:
    """The revision of perturbation `name`'s definition (1 until what its severities mean changes)."""
    return lookup("perturbation", name, PERTURBATIONS).revision


def cache_key(name: str, severity: float) -> list:
    """A perturbation's part of a result's cache key: [name, severity], and its revision when past the first
    (results computed before a definition changed keep their keys; those after it get new ones)."""
    rev = revision(name)
    return [name, severity] if rev == 1 else [name, severity, rev]


def spec_text(spec: PerturbationSpec | str) -> str:
    """'object_mass=3:0 (revision 2)': what a result file records of a perturbation (the revision past the first)."""
    if isinstance(spec, str):
        spec = PerturbationSpec.parse(spec)
    rev = revision(spec.name)
    return f"{spec.name}={spec.severity:g}:{spec.seed}" + (f" (revision {rev})" if rev > 1 else "")


def apply_perturbations(env: gym.Env, specs) -> gym.Env:
    for spec in specs:
        env = make_perturbation(env, spec)
    return env
