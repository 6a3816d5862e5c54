"""`avavla curve`: a Stage 3 run's start, snapshots and end evaluated on paired episodes against env steps."""

import importlib.util
import json

import pytest
import torch

import avavla.evaluation.curve as curve_module
from avavla.cli import main
from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.run import JsonlLogger, StageRun

pytestmark = pytest.mark.sim


def tiny_run(root, stale_snapshot: bool = False):
    """A run folder as Stage 3 leaves it: warmup/policy, two snapshots, ppo/policy at iteration 3.

    Every point has the same weights (so paired differences are exactly 0); stale_snapshot adds one at
    iteration 5, which a longer earlier run would have left."""
    torch.manual_seed(0)
    policy = AVAPolicy(AVAConfig.preset("tiny", image_size=32))
    logger = JsonlLogger(root / "log.jsonl", True)
    StageRun(stage="warmup", root=root, logger=logger, show_progress=False).save(policy, 1, done=True)
    ppo = StageRun(stage="ppo", root=root, logger=logger, show_progress=False)
    for it, steps in ((1, 40), (2, 80)) + (((5, 200),) if stale_snapshot else ()):
        ppo.snapshot(policy, it, steps)
    ppo.save(policy, 3, done=True, metrics={"charts/env_steps": 120})
    return policy


def args(run, *extra):
    base = ["curve", str(run), "--suite", "reach", "--episodes-per-task", "2", "--seeds", "0,1"]
    return base + ["--max-steps", "4", "--sync", "--no-progress", *extra]


def test_curve_evaluates_each_point_on_paired_sets_and_keeps_finished_ones(tmp_path, monkeypatch, capsys):
    tiny_run(tmp_path)
    assert main(args(tmp_path, "--fixed-depth", "2")) == 0
    told = json.loads((tmp_path / "curve" / "curve.json").read_text())
    points = told["points"]
    assert [(p["iteration"], p["env_steps"]) for p in points] == [(0, 0), (1, 40), (2, 80), (3, 120)]
    folders = ["warmup/policy", "ppo_snapshots/iter_0001/policy", "ppo_snapshots/iter_0002/policy", "ppo/policy"]
    assert [p["policy"] for p in points] == [str(tmp_path / f) for f in folders]
    assert all(p["episodes"] == 4 for p in points)  # 2 tasks-episodes x 2 evaluation sets
    assert points[0]["vs_start"] is None
    # the same weights on the same episodes: every paired difference is exactly zero
    assert all(p["vs_start"] == 0.0 and p["vs_start_ci95"] == [0.0, 0.0] for p in points[1:])
    assert all(p["mean_reasoning_iterations"] == 2.0 for p in points)
    if importlib.util.find_spec("matplotlib"):  # avavla[plot]
        assert (tmp_path / "curve" / "curve.png").is_file()
    rows = (tmp_path / "curve" / "curve.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("iteration,env_steps")
    assert "reproduce: avavla curve" in capsys.readouterr().err

    calls = []
    monkeypatch.setattr(curve_module, "evaluate_point", lambda *a: calls.append(a))
    assert main(args(tmp_path, "--fixed-depth", "2")) == 0
    assert calls == []  # every folder holds its finished evaluation: nothing reruns
    # another depth in the same folders is another evaluation: each point and set is run again, and its
    # old marker is gone while it runs, so a kill cannot leave depth-2 results passing for depth 3's
    marker_during = []
    monkeypatch.setattr(
        curve_module, "evaluate_point", lambda point, a, seed, out: marker_during.append((out / "point.json").exists())
    )
    assert main(args(tmp_path, "--fixed-depth", "3")) == 0
    assert marker_during == [False] * 8  # 4 points x 2 sets
    told = json.loads((tmp_path / "curve" / "iter_0002" / "set1" / "point.json").read_text())
    assert told["fixed_depth"] == 3 and told["seed"] == 1


def test_curve_reruns_a_point_whose_weights_changed_and_ignores_stale_snapshots(tmp_path, monkeypatch):
    policy = tiny_run(tmp_path, stale_snapshot=True)
    calls = []
    monkeypatch.setattr(curve_module, "evaluate_point", lambda point, a, seed, out: calls.append(point.iteration))
    monkeypatch.setattr(curve_module, "evaluated", lambda folder, settings: True)
    monkeypatch.setattr(curve_module, "load_run", lambda folder: None)
    monkeypatch.setattr(curve_module, "summarise", lambda points, runs: [])
    points = curve_module.curve_points(tmp_path)
    # the stage ended at 3: iteration 5's snapshot is not this run's, and the final policy is kept
    assert [(p.iteration, p.policy.name, p.policy.parent.name) for p in points][-1] == (3, "policy", "ppo")
    assert [p.iteration for p in points] == [0, 1, 2, 3]

    settings = []
    monkeypatch.setattr(curve_module, "evaluated", lambda folder, s: settings.append(s) or True)
    monkeypatch.setattr(curve_module, "to_csv", lambda rows: "")
    monkeypatch.setattr(curve_module, "markdown", lambda rows: "")
    monkeypatch.setattr(curve_module, "plot_curve", lambda *a: None)
    assert main(args(tmp_path, "--fixed-depth", "2")) == 0
    before = {s["policy"]: s["weights"] for s in settings}
    assert len(before) == 4
    with torch.no_grad():
        next(policy.model.parameters()).add_(1.0)
    ppo = StageRun(stage="ppo", root=tmp_path, logger=JsonlLogger(tmp_path / "log.jsonl", True), show_progress=False)
    ppo.snapshot(policy, 2, 80)  # new weights at a path the curve has evaluated
    settings.clear()
    assert main(args(tmp_path, "--fixed-depth", "2")) == 0
    after = {s["policy"]: s["weights"] for s in settings}
    changed = [k for k in after if after[k] != before[k]]
    assert changed == [str(tmp_path / "ppo_snapshots" / "iter_0002" / "policy")]


def test_curve_refuses_a_run_without_stage3_and_bad_seeds(tmp_path):
    with pytest.raises(SystemExit, match="no warmup/policy to start"):
        main(args(tmp_path))
    with pytest.raises(SystemExit, match="no ppo policy or snapshot"):
        main(args(tmp_path, "--start", ""))
    tiny_run(tmp_path)
    for seeds in ("0,0", "-1", "a"):
        with pytest.raises(SystemExit, match="--seeds"):
            main(["curve", str(tmp_path), "--seeds", seeds])
    (tmp_path / "ppo_snapshots" / "iter_0001" / "snapshot.json").write_text("[1]")
    with pytest.raises(SystemExit, match="iter_0001/snapshot.json: expected a JSON object"):
        main(args(tmp_path))
    with pytest.raises(SystemExit):  # argparse: one budget or the other
        main(args(tmp_path, "--fixed-depth", "2", "--tau", "0.5"))
