"""Expert target extraction (no simulator)."""

from __future__ import annotations

import numpy as np

from avavla.data.expert import expert_target


class _Stub:
    def __init__(self, target):
        self.target = target

    @staticmethod
    def _parse_obs(obs):
        return {"obs": obs}

    def _desired_pos(self, o_d):
        return self.target


def test_target_from_desired_pos_and_scalar_broadcast():
    state = np.arange(39, dtype=float)
    np.testing.assert_array_equal(expert_target(_Stub(np.array([1.0, 2.0, 3.0])), state), [1, 2, 3])
    np.testing.assert_array_equal(expert_target(_Stub(np.float64(0.2)), state), [0.2, 0.2, 0.2])  # handle-pull-v3


def test_target_falls_back_to_goal():
    state = np.arange(39, dtype=float)
    np.testing.assert_array_equal(expert_target(object(), state), state[36:39])
