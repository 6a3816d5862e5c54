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


def test_suite_seeds_apply_to_the_named_later_suite_only(tmp_path):
    """`--suite-seeds mt50=0`: MT10 on the run's seeds, MT50's rows evaluated (and trained) on seed 0 alone."""
    from avavla.experiments.cache import Cache
    from avavla.experiments.runner import Context
    from avavla.experiments.tables import evaluate_rows
    from avavla.experiments.variants import ROWS

    scale = SCALES["full"].with_suite_seeds({"mt50": (0,)})
    assert [s.seeds for s in scale.suites] == [None, (0,)]
    ctx = Context(scale, (0, 1, 2), tmp_path, Cache(tmp_path / "cache", progress=False), progress=False)
    asked = []

    def evaluate(row, seed, suite=None, perturbations=(), n_envs=None):
        asked.append(((suite or scale.suite).suite, seed))
        cell = {"n_episodes": 10, "n_success": 5 + seed, "pc_success": 50.0 + 10 * seed}
        return {**cell, "mean_reasoning_steps": 1.0, "per_task": {"reach-v3": 50.0}, "per_group": {"easy": 50.0}}

    ctx.evaluate = evaluate
    mt10 = evaluate_rows(ctx, [ROWS["bc"]], scale.suites[0])
    mt50 = evaluate_rows(ctx, [ROWS["bc"]], scale.suites[1])
    assert asked == [("mt10", 0), ("mt10", 1), ("mt10", 2), ("mt50", 0)]
    assert mt10["bc"]["rate"]["n_episodes"] == 30 and mt50["bc"]["rate"]["n_episodes"] == 10
    assert mt50["bc"]["rate"]["seeds_t95"] is None  # one seed: no interval over seeds


@pytest.mark.parametrize(
    "seeds, match",
    [
        ({"mt10": (0,)}, "the benchmark suite 'mt10' takes --seeds"),
        ({"mt100": (0,)}, r"later suites \['mt50'\]"),
    ],
)
def test_suite_seeds_refuse_the_benchmark_and_unknown_suites(seeds, match):
    with pytest.raises(ValueError, match=match):
        SCALES["full"].with_suite_seeds(seeds)


@pytest.mark.parametrize(
    "arg, match",
    [
        ("mt50", "expected SUITE=SEEDS like mt50=0"),
        ("mt50=a", "expected comma-separated integers"),
        ("mt10=0", "takes --seeds"),
    ],
)
def test_cli_suite_seeds_errors_say_what_is_expected(tmp_path, arg, match):
    with pytest.raises(SystemExit, match=match):
        cli_main(["main", "--scale", "full", "--suite-seeds", arg, "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())
