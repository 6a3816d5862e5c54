"""`avavla curve`: a Stage 3 run's start, snapshots and end evaluated on paired episodes against env steps."""

import json

import pytest
import torch

import avavla.evaluation.curve as curve_module
from avavla.cli import main
from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.run import JsonlLogger, StageRun

pytestmark = pytest.mark.sim


def tiny_run(root):
    """A run folder as Stage 3 leaves it: warmup/policy, two snapshots, ppo/policy at iteration 3."""
    torch.manual_seed(0)
    policy = AVAPolicy(AVAConfig.preset("tiny", image_size=32))
    logger = JsonlLogger(root / "log.jsonl", True)
    StageRun(stage="warmup", root=root, logger=logger, show_progress=False).save(policy, 1, done=True)
    ppo = StageRun(stage="ppo", root=root, logger=logger, show_progress=False)
    for it, steps in ((1, 40), (2, 80)):
        ppo.snapshot(policy, it, steps)
    ppo.save(policy, 3, done=True, metrics={"charts/env_steps": 120})


def args(run, *extra):
    base = ["curve", str(run), "--suite", "reach", "--episodes-per-task", "2", "--seeds", "0,1"]
    return base + ["--max-steps", "4", "--sync", "--no-progress", *extra]


def test_curve_evaluates_each_point_on_paired_sets_and_keeps_finished_ones(tmp_path, monkeypatch, capsys):
    tiny_run(tmp_path)
    assert main(args(tmp_path, "--fixed-depth", "2")) == 0
    told = json.loads((tmp_path / "curve" / "curve.json").read_text())
    points = told["points"]
    assert [(p["iteration"], p["env_steps"]) for p in points] == [(0, 0), (1, 40), (2, 80), (3, 120)]
    assert all(p["episodes"] == 4 for p in points)  # 2 tasks-episodes x 2 evaluation sets
    assert points[0]["vs_start"] is None
    # the same weights on the same episodes: every paired difference is exactly zero
    assert all(p["vs_start"] == 0.0 and p["vs_start_ci95"] == [0.0, 0.0] for p in points[1:])
    assert all(p["mean_reasoning_iterations"] == 2.0 for p in points)
    assert (tmp_path / "curve" / "curve.png").is_file()
    rows = (tmp_path / "curve" / "curve.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("iteration,env_steps")
    assert "reproduce: avavla curve" in capsys.readouterr().err

    calls = []
    monkeypatch.setattr(curve_module, "evaluate_point", lambda *a: calls.append(a))
    assert main(args(tmp_path, "--fixed-depth", "2")) == 0
    assert calls == []  # every folder holds its finished evaluation: nothing reruns
    # another depth is another evaluation: it is run (here: asked for, and nothing written)
    with pytest.raises(SystemExit, match="no eval_info.json"):
        main(args(tmp_path, "--fixed-depth", "3", "--out", str(tmp_path / "other")))
    assert len(calls) == 1


def test_curve_refuses_a_run_without_stage3_and_bad_seeds(tmp_path):
    with pytest.raises(SystemExit, match="no ppo policy or snapshot"):
        main(args(tmp_path))
    tiny_run(tmp_path)
    with pytest.raises(SystemExit, match="--seeds"):
        main(["curve", str(tmp_path), "--seeds", "0,0"])
