"""Choosing a scale's suites (`avavla experiment --suites`)."""

import pytest

from avavla.experiments import SCALES
from avavla.experiments.cli import cli_main


def test_only_suites_keeps_the_given_suites_in_order():
    full = SCALES["full"]
    assert [s.suite for s in full.suites] == ["mt10", "mt50"]
    assert [s.suite for s in full.only_suites(["mt10"]).suites] == ["mt10"]
    swapped = full.only_suites(["mt50", "mt10"])
    assert swapped.suite.suite == "mt50" and swapped.suite.sets == full.suites[1].sets
    assert full.suites[0].suite == "mt10"  # the scale itself is unchanged


@pytest.mark.parametrize("names", [[], ["mt10", "mt10"], ["mt10", "libero_10"]])
def test_only_suites_refuses_what_the_scale_lacks(names):
    with pytest.raises(ValueError, match="distinct suites of the 'full' scale"):
        SCALES["full"].only_suites(names)


def test_cli_suites_error_names_the_choices(tmp_path):
    with pytest.raises(SystemExit, match=r"suites \['mt100'\].*\['mt10', 'mt50'\].*not among them"):
        cli_main(["main", "--scale", "full", "--suites", "mt100", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())  # refused before anything ran


def test_results_record_the_commit_the_run_started_on(tmp_path, monkeypatch):
    """An experiment runs for hours; commits made meanwhile are not the code it imported."""
    import avavla.experiments.runner as runner

    heads = iter(["commit-at-start", "commit-later"])
    monkeypatch.setattr(runner, "git_commit", lambda: next(heads))

    def body(ctx):
        runner.git_commit()  # someone commits while the experiment runs
        return runner.Result(rows={}, table="| a |\n| --- |\n")

    exp = runner.Experiment("fake", "a fake", "tab:none", body)
    results = runner.run_experiment(exp, SCALES["demo"], (0,), tmp_path, progress=False)
    assert results["git_commit"] == "commit-at-start"
