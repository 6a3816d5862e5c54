"""Seed ranges: demonstrations and training never see an evaluation layout.

Episode seeds fix object and goal positions (`MetaWorldEnv.reset(seed=...)`). Collection and
training use seeds below EVAL_SEED_OFFSET; evaluation episode e of run seed s uses
EVAL_SEED_OFFSET + s * EVAL_SEEDS_PER_RUN + e, so runs with different seeds never overlap.
Stage 4's closed-loop calibration rollouts (calibrate.frames="rollouts") are training episodes
in their own block, CALIBRATION_SEED_OFFSET and up, below the evaluation seeds.
"""

from __future__ import annotations

EVAL_SEED_OFFSET = 10_000  # first evaluation seed; training/collection seeds must stay below it
EVAL_SEEDS_PER_RUN = 1_000  # episodes per task one evaluation run may use
CALIBRATION_SEED_OFFSET = 9_000  # first calibration-rollout seed; the block ends at EVAL_SEED_OFFSET


def eval_episode_seed(run_seed: int, episode: int) -> int:
    """Seed of evaluation episode `episode` (per task) in the run seeded `run_seed`."""
    if not isinstance(run_seed, int) or run_seed < 0:
        raise ValueError(f"evaluation seed must be a non-negative int, got {run_seed!r}")
    if not 0 <= episode < EVAL_SEEDS_PER_RUN:
        raise ValueError(f"episode index must be in [0, {EVAL_SEEDS_PER_RUN}), got {episode!r}")
    return EVAL_SEED_OFFSET + run_seed * EVAL_SEEDS_PER_RUN + episode


def calibration_seed(run_seed: int, episode: int) -> int:
    """Seed of calibration rollout `episode` of the run seeded `run_seed`: a training seed in
    [CALIBRATION_SEED_OFFSET, EVAL_SEED_OFFSET), never an evaluation layout."""
    if not isinstance(run_seed, int) or run_seed < 0 or not isinstance(episode, int) or episode < 0:
        raise ValueError(f"need non-negative int seed and episode, got {run_seed!r}, {episode!r}")
    block = EVAL_SEED_OFFSET - CALIBRATION_SEED_OFFSET
    return CALIBRATION_SEED_OFFSET + (run_seed * 101 + episode) % block


def is_eval_seed(seed: int) -> bool:
    """True for seeds reserved to evaluation (collection code should refuse them)."""
    return seed >= EVAL_SEED_OFFSET
