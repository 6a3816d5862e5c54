"""Meta-World v3 environments: tasks, suites, instructions, rendering, perturbations, vector envs.

Suites, instructions and seeds import without MuJoCo; the env classes load it on first use
(`from avavla.envs import MetaWorldEnv`), after choosing the GL backend.
"""

from __future__ import annotations

import importlib

from avavla.envs.instructions import INSTRUCTIONS, instruction_for
from avavla.envs.seeding import EVAL_SEED_OFFSET, calibration_seed, eval_episode_seed, is_eval_seed
from avavla.envs.suites import ALL_TASKS, GROUPS, MT10, SUITES, canonical_task, resolve_suite, task_group

_LAZY = {
    "EnvConfig": "avavla.envs.metaworld_env",
    "MetaWorldEnv": "avavla.envs.metaworld_env",
    "make_env": "avavla.envs.metaworld_env",
    "validate_action": "avavla.envs.metaworld_env",
    "STATE_KEY": "avavla.envs.metaworld_env",
    "IMAGE_PREFIX": "avavla.envs.metaworld_env",
    "CAMERAS": "avavla.envs.rendering",
    "CameraRenderer": "avavla.envs.rendering",
    "make_vector_env": "avavla.envs.vector",
    "PERTURBATIONS": "avavla.envs.perturbations",
    "PerturbationSpec": "avavla.envs.perturbations",
    "make_perturbation": "avavla.envs.perturbations",
    "apply_perturbations": "avavla.envs.perturbations",
}

__all__ = [
    "ALL_TASKS",
    "EVAL_SEED_OFFSET",
    "GROUPS",
    "INSTRUCTIONS",
    "MT10",
    "SUITES",
    "calibration_seed",
    "canonical_task",
    "eval_episode_seed",
    "instruction_for",
    "is_eval_seed",
    "resolve_suite",
    "task_group",
    *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'avavla.envs' has no attribute {name!r}")
