"""Batch-1 latency on held-out frames: the compared rows' calls interleave frame by frame, warmup untimed."""

import torch

from avavla.experiments.measure import _timed_calls


class Recorder:
    """A stand-in policy that logs (name, frame) for every call and reports a fixed reasoning depth."""

    def __init__(self, name, log, steps):
        self.name, self.log, self.steps = name, log, steps
        self.device = torch.device("cpu")
        self.last_info = {}

    def reset(self):
        pass

    def predict_action_chunk(self, batch):
        self.log.append((self.name, batch["frame"]))
        self.last_info = {"reasoning_steps": [self.steps]}


def test_rows_interleave_on_the_same_frames_and_warmup_is_not_timed():
    log = []
    policies = {k: Recorder(k, log, s) for k, s in (("a", 1), ("b", 3), ("c", 6))}
    frames = [{"frame": i} for i in range(5)]
    out = _timed_calls(policies, {k: frames for k in policies}, warmup=2)
    assert len(log) == 3 * (2 + 5)
    # every round calls each row once on the same frame, the first row rotating: no row always goes first
    rounds = [log[3 * i : 3 * i + 3] for i in range(7)]
    assert all(len({f for _, f in r}) == 1 and {n for n, _ in r} == {"a", "b", "c"} for r in rounds)
    assert [r[0][0] for r in rounds[:3]] == ["a", "b", "c"]
    assert [r[0][1] for r in rounds] == [0, 1, 0, 1, 2, 3, 4]  # two warmup rounds, then every frame once
    assert {k: v["n_frames"] for k, v in out.items()} == {"a": 5, "b": 5, "c": 5}
    assert {k: v["mean_steps"] for k, v in out.items()} == {"a": 1.0, "b": 3.0, "c": 6.0}
    assert all(v["mean_ms"] > 0 and v["p90_ms"] >= v["p50_ms"] for v in out.values())


def test_a_single_row_is_timed_alike():
    log = []
    out = _timed_calls({"a": Recorder("a", log, 2)}, {"a": [{"frame": i} for i in range(3)]}, warmup=5)
    assert [f for _, f in log] == [0, 1, 2, 0, 1, 2]  # warmup capped at the frames there are
    assert out["a"]["n_frames"] == 3
