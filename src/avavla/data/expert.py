"""One Meta-World scripted-expert episode, recorded frame by frame into an `Episode`.

The experts (`metaworld.policies.ENV_POLICY_MAP`) act on the 39-d state, which our env exposes only
as info["privileged"]["full_state"]; the recorded observation is what a policy sees (images +
4-d state). Frame t holds obs_t, the action taken at t, and `next.*` = the outcome of that action.
"""

from __future__ import annotations

import warnings

import numpy as np

from avavla.data.features import IMAGE_PREFIX, STATE_KEY
from avavla.data.labels import episode_labels
from avavla.data.writer import Episode
from avavla.envs.seeding import EVAL_SEED_OFFSET

# Collection seeds of --seed s: s * SEEDS_PER_RUN + episode * max_attempts + attempt (mod the eval offset).
SEEDS_PER_RUN = 1_000


def collection_seed(run_seed: int, episode: int, attempt: int, max_attempts: int) -> int:
    """Env seed of one collection attempt; always below the evaluation range (avavla.envs.seeding)."""
    if not 0 <= attempt < max_attempts or episode < 0 or run_seed < 0:
        raise ValueError(
            f"bad collection seed inputs: run_seed={run_seed}, episode={episode}, attempt={attempt}/{max_attempts}"
        )
    return (run_seed * SEEDS_PER_RUN + episode * max_attempts + attempt) % EVAL_SEED_OFFSET


def make_expert(task: str):
    """The scripted policy of a task ('pick-place-v3')."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()


def expert_target(expert, full_state: np.ndarray) -> np.ndarray:
    """The position the expert steers the hand to this step (its current sub-goal).

    48 of the 50 experts compute it in `_desired_pos`; reach-v3 steers to the goal and
    drawer-open-v3 inlines its targets, so both fall back to the goal position. handle-pull-v3
    returns a bare z in one branch, which `move` broadcasts: (z, z, z) is what it steers to.
    """
    if hasattr(expert, "_desired_pos"):
        target = np.asarray(expert._desired_pos(expert._parse_obs(full_state)), np.float64)
        return np.broadcast_to(target, (3,)).copy()
    return np.asarray(full_state[36:39], np.float64)


def run_expert_episode(
    env, expert, seed: int, max_steps: int, hold_steps: int = 0, action_noise: float = 0.0
) -> tuple[Episode, bool]:
    """Roll the expert out from `env.reset(seed=seed)` until success (and `hold_steps` more steps of
    the expert after it: an env made with terminate_on_success=False) or `max_steps`.

    action_noise > 0 is DART (Laskey et al. 2017): the env executes the expert's action plus
    N(0, action_noise^2) per dimension (clipped to [-1, 1]) while the frame records the expert's
    clean action, so the demonstrations visit states off the expert's path and label each with
    the correction back to it. The noise is drawn from the episode's seed."""
    noise = np.random.default_rng([int(seed), 0xDA27]) if action_noise > 0 else None
    obs, info = env.reset(seed=seed)
    image_keys = [k for k in obs if k.startswith(IMAGE_PREFIX)]
    rec: dict[str, list] = {k: [] for k in (*image_keys, STATE_KEY, "action", "full", "target", "reward", "success")}
    success, held = False, 0
    for _ in range(max_steps):
        full = np.asarray(info["privileged"]["full_state"], np.float64)
        with warnings.catch_warnings():  # the experts warn about their own gains on every step
            warnings.simplefilter("ignore")
            action = np.clip(expert.get_action(full), -1.0, 1.0).astype(np.float32)
            target = expert_target(expert, full)
        for k in image_keys:
            rec[k].append(obs[k])
        rec[STATE_KEY].append(obs[STATE_KEY])
        rec["action"].append(action)
        rec["full"].append(full)
        rec["target"].append(target)
        executed = action
        if noise is not None:
            executed = np.clip(action + action_noise * noise.standard_normal(action.shape), -1.0, 1.0)
            executed = executed.astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(executed)
        rec["reward"].append(reward)
        rec["success"].append(bool(info["success"]))
        held += success  # steps recorded after the first success
        success = success or bool(info["success"])
        if terminated or truncated or (success and held >= hold_steps):
            break
    return _to_episode(env, rec, image_keys, seed), success


def _to_episode(env, rec: dict[str, list], image_keys: list[str], seed: int) -> Episode:
    base = env.unwrapped
    T = len(rec["action"])
    frames = {k: np.stack(rec[k]) for k in image_keys}
    frames.update(episode_labels(base.task, np.stack(rec["full"]), np.stack(rec["target"])))
    frames.update(
        {
            STATE_KEY: np.stack(rec[STATE_KEY]).astype(np.float32),
            "action": np.stack(rec["action"]),
            "next.reward": np.asarray(rec["reward"], np.float32),
            "next.success": np.asarray(rec["success"], bool),
            "next.done": np.arange(T) == T - 1,
        }
    )
    return Episode(task=base.instruction, frames=frames, meta={"task_name": base.task, "seed": int(seed)})
