"""`avavla experiment` and `avavla report` as a user runs them (the tiny scale registered as --scale tiny)."""

import json
import re

import pytest

from avavla.cli import main
from avavla.experiments import EXPERIMENTS, SCALES


def test_list_shows_all_twelve(capsys):
    assert main(["experiment", "--list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(EXPERIMENTS) and len(lines) == 12
    assert "PROXY" in lines[-1] and "tab:transfer" in lines[-1]


def test_bad_names_and_seeds_are_one_line_errors():
    with pytest.raises(SystemExit, match="unknown experiment 'ablations'; did you mean 'ablation'"):
        main(["experiment", "ablations"])
    with pytest.raises(SystemExit, match="unknown scale 'ful'; did you mean 'full'"):
        main(["experiment", "main", "--scale", "ful"])
    with pytest.raises(SystemExit, match="--seeds '0,x'"):
        main(["experiment", "main", "--seeds", "0,x"])


@pytest.mark.sim
def test_cli_runs_an_experiment_and_the_report_renders_it(tiny_scale, out, monkeypatch, capsys):
    monkeypatch.setitem(SCALES, "tiny", tiny_scale)
    assert main(["experiment", "main", "--scale", "tiny", "--seeds", "0", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr()
    assert "wrote" in printed.out and f"avavla report {out}" in printed.err
    saved = json.loads((out / "main" / "results.json").read_text())
    assert saved["command"] == f"avavla experiment main --scale tiny --seeds 0 --out {out}"
    assert main(["report", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert "## main: " in report and "`tab:sota_exps`" in report and "| AVA-VLA (full" in report
    for link in re.findall(r"!\[[^]]*\]\(([^)]+)\)", report):  # plots are embedded by paths that exist
        assert (out / link).is_file(), link
    for name in EXPERIMENTS:  # each experiment has its section, or the command that makes it
        assert f"## {name}: " in report or f"avavla experiment {name} --scale tiny" in report


def test_report_of_an_empty_folder_says_what_to_run(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "run `avavla experiment NAME" in capsys.readouterr().err


def test_report_names_a_suite_run_on_its_own_seeds(tmp_path):
    """`main --suite-seeds mt50=0`: the section's header says which suite ran on fewer seeds."""
    from avavla.experiments.report import section

    res = {
        "title": "success per suite",
        "paper_table": "tab:sota_exps",
        "scale": "full",
        "suite": "mt10",
        "eval_episodes_per_task": 10,
        "eval_max_steps": 500,
        "seeds": [0, 1, 2],
        "suite_seeds": {"mt50": [0]},
        "seconds": 1.0,
        "cells_computed": 0,
        "command": "avavla experiment main --scale full --suite-seeds mt50=0",
        "claims": [],
        "plots": [],
    }
    text = section("main", res, tmp_path)
    assert "seeds [0, 1, 2] (mt50: [0])," in text
    assert "seeds [0, 1, 2]," in section("main", {**res, "suite_seeds": {}}, tmp_path)
