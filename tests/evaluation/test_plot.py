import json
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

from avavla.evaluation.plot import (  # noqa: E402
    _read_eval,
    cli_main,
    curves_title,
    numeric_series,
    panels,
    read_log,
    rolling_mean,
)


def write_run(run):
    rows = [{"stage": "bc", "step": s, "time": 0.0, "loss": 1.0 / s, "val/loss": 2.0 / s} for s in (25, 50, 75)]
    rows += [
        {
            "stage": "ppo",
            "step": i,
            "time": 0.0,
            "charts/env_steps": 1000 * i,
            "charts/success_rate": 0.1 * i,
            "charts/mean_reasoning_iterations": 6.0,
            "charts/success_rate/reach-v3": 0.25 * i,
            "charts/success_rate/push-v3": 1.0,
            "done": True,
        }
        for i in (1, 2, 3)
    ]
    rows.append({"stage": "bc", "step": 50, "time": 1.0, "loss": 0.5, "val/loss": 0.5})  # re-logged after a resume
    (run / "log.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + '\n{"stage": "bc", "st')
    (run / "calibrate").mkdir()
    sweep = [
        {"tau": t, "mean_steps": 6 - 5 * (1 - t), "risk": 0.2 * (1 - t), "action_error": 0.1} for t in (0.3, 0.6, 0.9)
    ]
    (run / "calibrate" / "calibration.json").write_text(json.dumps({"tau": 0.6, "tau_source": "ltt", "sweep": sweep}))


def test_read_log_keeps_the_last_row_per_step_and_skips_a_cut_line(tmp_path):
    write_run(tmp_path)
    log = read_log(tmp_path / "log.jsonl")
    assert [r["step"] for r in log["bc"]] == [25, 50, 75] and log["bc"][1]["loss"] == 0.5
    assert len(log["ppo"]) == 3


def test_plot_writes_a_png_per_stage_calibration_and_success(tmp_path, capsys):
    write_run(tmp_path)
    ev = tmp_path / "ev"
    ev.mkdir()
    (ev / "eval_info.json").write_text(json.dumps({"per_task": {"reach-v3": {"pc_success": 50.0}}}))  # the old form
    new = tmp_path / "new"
    new.mkdir()
    entry = {
        "task_group": "easy",
        "task_id": 23,
        "task": "reach-v3",
        "metrics": {"successes": [True], "pc_success": 100.0},
    }
    (new / "eval_info.json").write_text(json.dumps({"per_task": [entry]}))  # lerobot's schema
    assert cli_main([str(tmp_path), "--evals", f"bc={ev}", f"full={new}"]) == 0
    for name in ("curves_bc.png", "curves_ppo.png", "calibration.png", "success.png"):
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_curves_title_names_the_run_folder_for_a_relative_path(tmp_path, monkeypatch):
    (tmp_path / "runs" / "s0-grp" / "plots").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    assert curves_title("ppo", Path("runs/s0-grp/plots")) == "ppo (s0-grp)"
    assert curves_title("bc", tmp_path / "runs" / "s0-grp" / "plots") == "bc (s0-grp)"


def test_plot_refuses_a_folder_without_a_log(tmp_path, capsys):
    assert cli_main([str(tmp_path)]) == 2
    assert "no log.jsonl" in capsys.readouterr().err


def test_plot_draws_the_frontier_of_evaluations_that_report_reasoning(tmp_path):
    write_run(tmp_path)
    folders = []
    for tau, steps, ok in ((0.1, 1.2, [True, False]), (0.9, 4.5, [True, True]), (None, None, [False, True])):
        folder = tmp_path / f"ev{tau}"
        folder.mkdir()
        info = {"per_task": {"reach-v3": {"successes": ok, "seeds": [10_000, 10_001]}}}
        if steps is not None:  # the last one is a BC evaluation: no reasoning, not a point
            info["ava"] = {"mean_reasoning_steps": steps, "reasoning_unit": "iterations", "control_steps": 10}
        (folder / "eval_info.json").write_text(json.dumps(info))
        folders.append(f"tau{tau}={folder}")
    assert cli_main([str(tmp_path), "--evals", *folders]) == 0
    data = (tmp_path / "plots" / "frontier.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    (tmp_path / "plots" / "frontier.png").unlink()
    assert cli_main([str(tmp_path), "--evals", folders[0], folders[2]]) == 0  # one point: no frontier drawn
    assert not (tmp_path / "plots" / "frontier.png").exists()


def test_joined_evaluations_pool_episodes_and_weight_reasoning_by_control_steps(tmp_path):
    folders = []
    for seed, ok, steps, calls in ((0, [True, False], 1.0, 30), (1, [True, True], 4.0, 10)):
        folder = tmp_path / f"set{seed}"
        folder.mkdir()
        info = {"per_task": {"reach-v3": {"successes": ok, "seeds": [10_000 + 2 * seed, 10_001 + 2 * seed]}}}
        info["ava"] = {"mean_reasoning_steps": steps, "reasoning_unit": "iterations", "control_steps": calls}
        (folder / "eval_info.json").write_text(json.dumps(info))
        folders.append(str(folder))
    label, info = _read_eval("gate=" + "+".join(folders))
    assert label == "gate" and info["per_task"]["reach-v3"]["successes"] == [True, False, True, True]
    assert info["per_task"]["reach-v3"]["pc_success"] == 75.0
    assert info["ava"]["mean_reasoning_steps"] == (30 * 1.0 + 10 * 4.0) / 40 and info["ava"]["control_steps"] == 40
    with pytest.raises(ValueError, match="repeat episode seeds"):
        _read_eval(f"twice={folders[0]}+{folders[0]}")
    with pytest.raises(ValueError, match=r"LABEL=DIR\[\+DIR"):
        _read_eval(f"gate={folders[0]}+{tmp_path / 'missing'}")


def test_per_task_success_rates_share_one_panel_as_rolling_means(tmp_path):
    assert rolling_mean([0.0, 1.0, 0.5, 1.0], 2) == [0.0, 0.5, 0.75, 0.75]
    write_run(tmp_path)
    figure = panels(numeric_series(read_log(tmp_path / "log.jsonl")["ppo"], "charts/env_steps"), window=2)
    titles = [title for title, _ in figure]
    assert titles[:2] == ["charts/success_rate", "success rate per task (mean of 2 iterations)"]
    assert not any(t.startswith("charts/success_rate/") for t in titles)
    per_task = figure[1][1]
    assert per_task["reach-v3"] == ([1000, 2000, 3000], [0.25, 0.375, 0.625])
    assert per_task["push-v3"][1] == [1.0, 1.0, 1.0]


def test_frontier_draws_points_that_succeed_every_episode(tmp_path):
    """10 of 10 successes (the demo's AVA-VLA row) used to give a negative error bar and crash the demo's report."""
    write_run(tmp_path)
    folders = []
    for steps in (1.0, 6.0):
        folder = tmp_path / f"ev{steps}"
        folder.mkdir()
        info = {
            "per_task": {"reach-v3": {"successes": [True] * 10, "seeds": list(range(10_000, 10_010))}},
            "ava": {"mean_reasoning_steps": steps, "reasoning_unit": "iterations", "control_steps": 10},
        }
        (folder / "eval_info.json").write_text(json.dumps(info))
        folders.append(f"d{steps:g}={folder}")
    assert cli_main([str(tmp_path), "--evals", *folders]) == 0
    assert (tmp_path / "plots" / "frontier.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
