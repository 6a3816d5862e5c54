import types

import numpy as np
import pytest

from avavla.evaluation.policies import PolicyRunner, RandomPolicy


def fake_obs(n: int, size: int = 8) -> dict:
    return {
        "observation.images.corner2": np.zeros((n, size, size, 3), np.uint8),
        "observation.state": np.zeros((n, 4), np.float32),
        "task": ["reach the goal position"] * n,
    }


class ChunkPolicy:
    """infer() returns (N, 3, 4) chunks whose step index is the action value."""

    def __init__(self):
        self.calls = 0

    def reset(self):
        pass

    def infer(self, obs):
        self.calls += 1
        n = len(obs["observation.state"])
        return {"actions": np.broadcast_to(np.arange(3, dtype=np.float32)[None, :, None] / 4, (n, 3, 4))}


def test_random_policy_shape_and_range():
    actions = RandomPolicy(seed=0).select_action(fake_obs(5))
    assert actions.shape == (5, 4) and np.all(np.abs(actions) <= 1)


def test_runner_plays_infer_chunks_open_loop():
    policy = ChunkPolicy()
    runner = PolicyRunner(policy)
    runner.reset()
    got = [runner.act(fake_obs(2), 2)[0, 0] for _ in range(4)]
    assert got == [0.0, 0.25, 0.5, 0.0] and policy.calls == 2
    runner.reset()  # a new batch of episodes drops the rest of the chunk
    runner.act(fake_obs(2), 2)
    assert policy.calls == 3


def test_runner_accepts_torch_tensors():
    torch = pytest.importorskip("torch")

    class TorchPolicy:
        def reset(self):
            pass

        def select_action(self, obs):
            return torch.zeros(len(obs["task"]), 4)

    assert PolicyRunner(TorchPolicy()).act(fake_obs(3), 3).shape == (3, 4)


def test_runner_rejects_bad_policies_and_outputs():
    with pytest.raises(ValueError, match="reset"):
        PolicyRunner(object())

    class Wrong:
        def reset(self):
            pass

        def select_action(self, obs):
            return np.zeros((2, 7))

    with pytest.raises(ValueError, match=r"shape \(2, 7\); expected \(2, 4\)"):
        PolicyRunner(Wrong()).act(fake_obs(2), 2)


def test_reasoning_trace_keeps_active_samples_of_each_new_call():
    from avavla.evaluation.policies import ReasoningTrace

    class Reasoner:  # what the trace reads of an AVAPolicy: usage counters and last_info
        reasoning_unit, tau, min_steps, max_steps = "iterations", 0.5, 1, 3
        usage = {"calls": 0}

        def call(self, steps):
            self.usage = {"calls": self.usage["calls"] + 1}
            scores = np.full((len(steps), 3), np.nan)
            for i, s in enumerate(steps):
                scores[i, :s] = 0.2 * np.arange(1, s + 1)
            self.last_info = {"reasoning_steps": np.array(steps), "exit_scores": scores, "timing": {"infer_ms": 2.0}}

    policy, trace = Reasoner(), ReasoningTrace()
    assert trace.summary(policy) is None  # nothing recorded: a baseline's eval_info has "ava": null
    policy.call([1, 3])
    trace.record(policy, np.array([True, True]))
    trace.record(policy, np.array([True, True]))  # an action from the queue: no new call, nothing recorded
    policy.call([2, 3])
    trace.record(policy, np.array([True, False]))  # the second env's episode has ended
    out = trace.summary(policy)
    assert out["control_steps"] == 3 and out["mean_reasoning_steps"] == 2.0
    assert out["reasoning_steps_histogram"] == {"1": 1, "2": 1, "3": 1}
    assert out["exit_score"]["mean"] == pytest.approx((0.2 + 0.6 + 0.4) / 3)
    assert out["exit_rule"] == {"tau": 0.5, "min_steps": 1, "max_steps": 3} and out["latency_ms"]["mean"] == 2.0
    policy.config = types.SimpleNamespace(exit_rule="agreement", agreement_eta=0.03)  # DeeR-VLA's rule: no tau
    assert trace.summary(policy)["exit_rule"] == {
        "min_steps": 1,
        "max_steps": 3,
        "rule": "agreement",
        "agreement_eta": 0.03,
    }
