"""A Meta-World v3 task as a gymnasium env with image + proprioception observations.

Observation (a `gymnasium.spaces.Dict`):
  "observation.images.<cam>"  uint8 (H, W, 3) per camera in `EnvConfig.cameras`
  "observation.state"         float32 (4,) = end-effector xyz + gripper opening (1.0 = open)
Object and goal positions are privileged: they ride in info["privileged"], never in the
observation (docs/architecture.md, section 3).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

# rendering first: it chooses the GL backend before mujoco (imported by metaworld) loads.
from avavla.envs.rendering import CAMERAS, CameraRenderer, set_camera_fovy  # isort: skip
from avavla.envs.instructions import instruction_for
from avavla.envs.suites import canonical_task
from avavla.utils.names import unknown_name_error

STATE_KEY = "observation.state"
IMAGE_PREFIX = "observation.images."
ACTION_DIM = 4


@dataclass
class EnvConfig:
    """Everything that defines one Meta-World env instance."""

    task: str = "pick-place-v3"  # Meta-World task, with or without the -v3 suffix
    image_size: int | tuple[int, int] = 64  # (height, width) of every camera image; an int means square
    cameras: tuple[str, ...] = ("corner2",)  # cameras rendered into the observation; () renders none
    max_steps: int = 500  # episode length before truncation (the MT50 protocol uses 500)
    seed: int | None = None  # seed of the first reset when reset() gets none; fixes object/goal positions
    instruction: str | None = None  # replaces the built-in instruction of `task`
    # corner2 at its native fovy 60 shows a puck as ~2 px at 64x64; 30 makes objects ~4x larger (measured:
    # docs/architecture.md, "Machine facts")
    fovy: dict[str, float] = field(default_factory=lambda: {"corner2": 30.0})
    perturbations: tuple = ()  # PerturbationSpec or "name=severity" strings, applied in order by make_env
    # success ends the episode (terminated=True); False keeps stepping to max_steps with info["success"]
    # per step (the collector's hold_steps records what the expert does after success)
    terminate_on_success: bool = True
    # side of render()'s frames (evaluation videos), rendered from the first camera at this size even when
    # the policy sees 64 px; 0: render() returns the observation's own image
    video_size: int = 256

    def __post_init__(self) -> None:
        self.task = canonical_task(self.task)
        if isinstance(self.image_size, int):
            self.image_size = (self.image_size, self.image_size)
        self.image_size = tuple(self.image_size)
        if len(self.image_size) != 2 or not all(isinstance(s, int) and s > 0 for s in self.image_size):
            raise ValueError(f"image_size must be a positive int or (height, width), got {self.image_size!r}")
        self.cameras = tuple(self.cameras)
        for cam in (*self.cameras, *self.fovy):
            if cam not in CAMERAS:
                raise unknown_name_error("camera", cam, CAMERAS)
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must not repeat, got {self.cameras!r}")
        for cam, value in self.fovy.items():
            if not 0 < value < 180:
                raise ValueError(f"fovy[{cam!r}] must be in (0, 180) degrees, got {value!r}")
        if not isinstance(self.video_size, int) or self.video_size < 0:
            raise ValueError(f"video_size must be an int >= 0 (0: the observation's size), got {self.video_size!r}")
        if not isinstance(self.max_steps, int) or self.max_steps <= 0:
            raise ValueError(f"max_steps must be a positive int, got {self.max_steps!r}")
        instruction_for(self.task, self.instruction)  # validates the override
        self.perturbations = tuple(self.perturbations)

    @property
    def image_keys(self) -> list[str]:
        return [IMAGE_PREFIX + cam for cam in self.cameras]


def _make_metaworld(task: str, max_steps: int):
    """A raw metaworld env whose object/goal positions are drawn from env.np_random at reset."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[task]()
    # The same switches metaworld's goal-observable classes flip, plus `seeded_rand_vec`, its own
    # option to draw positions from env.np_random (reset by env.seed) instead of global np.random.
    env._partially_observable = False  # goal xyz in state[36:39] for the privileged info / experts
    env.__dict__.pop("sawyer_observation_space", None)  # cached property depends on the flag above
    env._set_task_called = True
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.max_path_length = max_steps
    return env


class MetaWorldEnv(gym.Env):
    """One Meta-World v3 task; `reset(seed=s)` fixes the object and goal positions."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, cfg: EnvConfig | None = None, **overrides: Any):
        self.cfg = cfg = _with_overrides(cfg or EnvConfig(), overrides)
        self.render_mode = "rgb_array"
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        spaces = {k: gym.spaces.Box(0, 255, (*cfg.image_size, 3), np.uint8) for k in cfg.image_keys}
        spaces[STATE_KEY] = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self._mw = None
        self._renderer: CameraRenderer | None = None
        self._video: CameraRenderer | None = None  # render()'s own renderer at cfg.video_size, made on first use
        self.set_task(cfg.task, cfg.instruction)

    # --- task -------------------------------------------------------------------------------
    def set_task(self, task: str, instruction: str | None = None) -> None:
        """Switch to another task (rebuilds the MuJoCo model); the next reset starts it.

        `instruction` defaults to the config's override when `task` is the config's task.
        """
        task = canonical_task(task)
        if instruction is None and task == self.cfg.task:
            instruction = self.cfg.instruction
        if self._mw is None or task != self.task:
            self.close()
            self._mw = _make_metaworld(task, self.cfg.max_steps)
            set_camera_fovy(self._mw.model, self.cfg.fovy)
            if self.cfg.cameras:
                self._renderer = CameraRenderer(self._mw.model, self.cfg.cameras, self.cfg.image_size)
        self.task = task
        self.instruction = instruction_for(task, instruction)
        self._seeded = False
        self._last: tuple | None = None

    @property
    def model(self):
        """The live `mujoco.MjModel` (perturbation wrappers edit it; replaced by set_task)."""
        return self._mw.model

    @property
    def data(self):
        return self._mw.data

    # --- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            # First reset without a seed: the config's seed, else one drawn from gymnasium's RNG.
            seed = self.cfg.seed if self.cfg.seed is not None else int(self.np_random.integers(2**31))
        if seed is not None:
            self._mw.seed(int(seed))
            self._seeded = True
        state, _ = self._mw.reset()
        self._steps = 0
        obs, info = self._observe(state), self._info(state, success=False)
        self._last = (obs, 0.0, False, False, info)
        return obs, info

    def step(self, action):
        if self._last is None:
            raise RuntimeError("call reset() before step()")
        if self._last[2] or self._last[3]:
            raise RuntimeError(f"episode of {self.task} has ended (terminated or truncated); call reset()")
        action = validate_action(action)
        state, reward, _, _, mw_info = self._mw.step(action)
        self._steps += 1
        success = bool(mw_info["success"])
        terminated = success and self.cfg.terminate_on_success
        truncated = self._steps >= self.cfg.max_steps and not terminated
        obs, info = self._observe(state), self._info(state, success=success)
        self._last = (obs, float(reward), terminated, truncated, info)
        return self._last

    def render(self) -> np.ndarray:
        """Image of the first observation camera (H, W, 3) uint8: cfg.video_size square, or the
        observation's own image when video_size is 0."""
        if self._renderer is None:
            raise RuntimeError("render() needs at least one camera in EnvConfig.cameras")
        cam = self.cfg.cameras[0]
        if not self.cfg.video_size:
            return self._renderer.render(self._mw.data)[cam]
        if self._video is None:
            self._video = CameraRenderer(self._mw.model, (cam,), (self.cfg.video_size, self.cfg.video_size))
        return self._video.render(self._mw.data)[cam]

    def close(self) -> None:
        if self._video is not None:
            self._video.close()
            self._video = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._mw is not None:
            self._mw.close()

    # --- observation pieces -----------------------------------------------------------------
    def _observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        obs = {}
        if self._renderer is not None:
            for cam, img in self._renderer.render(self._mw.data).items():
                obs[IMAGE_PREFIX + cam] = img
        obs[STATE_KEY] = state[:4].astype(np.float32)  # hand xyz + gripper opening
        return obs

    def _info(self, state: np.ndarray, success: bool) -> dict[str, Any]:
        # 39-d layout (metaworld 3.1.1): [0:3] hand, [3] gripper, [4:7] object, [36:39] goal
        # (docs/architecture.md, "Machine facts").
        privileged = {
            "hand_pos": state[0:3].copy(),
            "obj_pos": state[4:7].copy(),
            "goal_pos": state[36:39].copy(),
            "full_state": state.astype(np.float64).copy(),
        }
        return {"success": success, "task": self.instruction, "task_name": self.task, "privileged": privileged}


def validate_action(action) -> np.ndarray:
    """A (4,) float64 action in [-1, 1], or a ValueError saying what was wrong."""
    arr = np.asarray(action, dtype=np.float64)
    if arr.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},) (dx, dy, dz, grip), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action must be finite, got {arr.tolist()}")
    # float32 rounding of a clipped 1.0 must pass; anything beyond is a policy bug, not noise.
    if np.any(np.abs(arr) > 1.0 + 1e-6):
        raise ValueError(f"action must lie in [-1, 1] (clip it first), got {arr.tolist()}")
    return np.clip(arr, -1.0, 1.0)


def _with_overrides(cfg: EnvConfig, overrides: dict[str, Any]) -> EnvConfig:
    if not overrides:
        return cfg
    from dataclasses import fields, replace

    known = [f.name for f in fields(EnvConfig)]
    for key in overrides:
        if key not in known:
            raise unknown_name_error("EnvConfig field", key, known)
    return replace(cfg, **overrides)


def make_env(cfg: EnvConfig | str | None = None, **overrides: Any) -> gym.Env:
    """A `MetaWorldEnv` wrapped in the perturbations its config lists. `cfg` may be a task name."""
    from avavla.envs.perturbations import apply_perturbations

    if isinstance(cfg, str):
        cfg = EnvConfig(task=cfg)
    env = MetaWorldEnv(cfg, **overrides)
    return apply_perturbations(env, env.cfg.perturbations)
