import json

import pytest

from avavla.evaluation.compare import cli_main, paired_diff, t_interval, wilson


def write_eval(folder, per_task):
    """per_task: {task: [0/1, ...]} with episode seeds 10000.."""
    folder.mkdir(parents=True)
    info = {
        "per_task": {t: {"successes": ok, "seeds": list(range(10_000, 10_000 + len(ok)))} for t, ok in per_task.items()}
    }
    (folder / "eval_info.json").write_text(json.dumps(info))
    return str(folder)


def test_wilson_matches_known_values():
    lo, hi = wilson(85, 100)
    assert lo == pytest.approx(76.7, abs=0.1) and hi == pytest.approx(90.7, abs=0.1)
    lo, hi = wilson(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-9) and 25 < hi < 35


def test_wilson_holds_the_rate_and_stays_in_0_100():
    # rounding used to put the upper end of 10/10 (and 27 other all-success counts up to 100) under 100
    for n in range(1, 201):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= 100.0 * k / n <= hi <= 100.0, (k, n, lo, hi)
    assert wilson(10, 10)[1] == 100.0 and wilson(0, 10)[0] == 0.0


def test_t_interval_needs_two_seeds_and_widens_with_spread():
    assert t_interval([80.0]) is None
    narrow, wide = t_interval([80.0, 82.0, 81.0]), t_interval([60.0, 100.0, 80.0])
    assert narrow[0] < 81 < narrow[1]
    assert wide[1] - wide[0] > 10 * (narrow[1] - narrow[0])
    assert t_interval([84.5, 79.0]) == (pytest.approx(46.8, abs=0.1), 100.0)  # a rate's interval stops at 100


def test_paired_diff_of_identical_runs_is_zero_and_detects_a_gain():
    import numpy as np

    a = np.array([0, 1] * 50)
    assert paired_diff(a, a) == (0.0, 0.0, 0.0)
    d, lo, hi = paired_diff(a, np.ones(100, int))
    assert d == 50.0 and 35 < lo < 50 < hi < 65


def test_cli_prints_pooled_rates_and_paired_difference(tmp_path, capsys):
    a = write_eval(tmp_path / "a", {"reach-v3": [0] * 10, "push-v3": [1] * 10})
    b = write_eval(tmp_path / "b", {"reach-v3": [1] * 10, "push-v3": [1] * 10})
    assert cli_main([f"bc={a}", f"ppo={b}", "--out", str(tmp_path / "t.md")]) == 0
    out = capsys.readouterr().out
    assert "| bc | 20 | 50.0" in out and "| ppo | 20 | 100.0" in out
    assert "+50.0" in out and "reproduce: avavla compare" in out
    assert (tmp_path / "t.md").read_text().startswith("| policy")


def test_lengths_give_median_steps_to_success_and_the_paired_change_where_both_succeed(tmp_path, capsys):
    def write(folder, ok, steps):
        folder.mkdir()
        seeds = list(range(10_000, 10_000 + len(ok)))
        metrics = {"successes": ok, "seeds": seeds, "episode_lengths": steps}
        (folder / "eval_info.json").write_text(json.dumps({"per_task": {"peg-insert-side-v3": metrics}}))
        return str(folder)

    a = write(tmp_path / "a", [1, 1, 1, 0], [200, 100, 300, 500])
    b = write(tmp_path / "b", [1, 0, 1, 1], [150, 500, 250, 400])  # faster where both succeed, one success traded
    assert cli_main([f"bc={a}", f"rl={b}", "--lengths"]) == 0
    out = capsys.readouterr().out
    assert "steps to success (median)" in out
    assert "| bc | 4 | 75.0" in out and " | 200 | - |" in out
    # both succeed on the first and third episodes: 150 - 200 and 250 - 300
    assert " | 250 | -50.0 (-50.0 to -50.0), 2 ep. |" in out
    old_file = write_eval(tmp_path / "old", {"peg-insert-side-v3": [1, 1, 1, 0]})  # no episode_lengths
    assert cli_main([f"bc={old_file}", f"rl={b}", "--lengths"]) == 0
    assert "| - | - |" in capsys.readouterr().out


def test_cli_refuses_unpaired_rows(tmp_path, capsys):
    a = write_eval(tmp_path / "a", {"reach-v3": [0] * 10})
    b = write_eval(tmp_path / "b", {"reach-v3": [1] * 5})
    assert cli_main([f"bc={a}", f"ppo={b}"]) == 2
    assert "different episodes" in capsys.readouterr().err


def test_cli_names_a_folder_without_results(tmp_path, capsys):
    assert cli_main([f"bc={tmp_path}"]) == 2
    assert "no eval_info.json" in capsys.readouterr().err


def test_cli_reads_lerobot_schema_beside_the_old_dict_form(tmp_path, capsys):
    from avavla.evaluation.schema import task_entry

    old = write_eval(tmp_path / "old", {"reach-v3": [0, 1, 0, 1]})
    new = tmp_path / "new"
    new.mkdir()
    entry = task_entry("reach-v3", {"successes": [True] * 4, "seeds": list(range(10_000, 10_004))})
    (new / "eval_info.json").write_text(json.dumps({"per_task": [entry]}))
    assert cli_main([f"old={old}", f"new={new}"]) == 0
    assert "| new | 4 | 100.0" in capsys.readouterr().out


def test_cli_adds_reasoning_and_latency_columns_when_evaluations_report_them(tmp_path, capsys):
    bc = write_eval(tmp_path / "bc", {"reach-v3": [1, 0]})
    runs = []
    for name, steps, control, p50 in (("s0", 1.0, 30, 2.0), ("s1", 4.0, 10, 4.0)):
        folder = write_eval(tmp_path / name, {"reach-v3": [1, 1]})
        info = json.loads((tmp_path / name / "eval_info.json").read_text())
        info["ava"] = {
            "mean_reasoning_steps": steps,
            "control_steps": control,
            "reasoning_unit": "iterations",
            "latency_ms": {"p50": p50},
        }
        (tmp_path / name / "eval_info.json").write_text(json.dumps(info))
        runs.append(folder)
    assert cli_main([f"bc={bc},{bc}", f"gate={runs[0]},{runs[1]}"]) == 0
    out = capsys.readouterr().out
    assert "reasoning / step" in out
    assert "| bc | 4 | 50.0" in out and "| - | - |" in out  # BC reports no reasoning
    assert "| 1.75 iterations | 3.00 |" in out  # weighted by control steps: (30 * 1 + 10 * 4) / 40


def test_by_group_pools_each_difficulty_group_and_averages_the_groups(tmp_path, capsys):
    # easy: reach 10/10, button-press 0/10 -> 50%; very hard: shelf-place 2/10 -> 20%; mean of groups 35%
    # (the episode mean would be 12/30 = 40%: published MT50 tables weigh groups, not episodes)
    a = write_eval(
        tmp_path / "a",
        {"reach-v3": [1] * 10, "button-press-v3": [0] * 10, "shelf-place-v3": [1, 1] + [0] * 8},
    )
    assert cli_main([f"bc={a}", "--by", "group"]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("| policy"))
    assert header.endswith("| easy | very_hard | mean of groups |") and "reach-v3" not in header
    assert "| bc | 30 | 40.0" in out and out.rstrip().splitlines()[2].endswith("| 50.0 | 20.0 | 35.0 |")


def test_by_group_refuses_tasks_outside_meta_world(tmp_path, capsys):
    a = write_eval(tmp_path / "a", {"libero_spatial/0": [1, 0]})
    assert cli_main([f"x={a}", "--by", "group"]) == 2
    assert "--by group needs Meta-World tasks" in capsys.readouterr().err


def test_tasks_pairs_a_single_task_evaluation_with_that_task_inside_a_suite_one(tmp_path, capsys):
    suite = write_eval(tmp_path / "suite", {"reach-v3": [1] * 10, "peg-insert-side-v3": [0] * 5 + [1] * 5})
    alone = write_eval(tmp_path / "alone", {"peg-insert-side-v3": [1] * 10})
    assert cli_main([f"warmup={suite}", f"ppo={alone}"]) == 2  # different episodes without --tasks
    assert "different episodes" in capsys.readouterr().err
    assert cli_main([f"warmup={suite}", f"ppo={alone}", "--tasks", "peg-insert-side-v3"]) == 0
    out = capsys.readouterr().out
    assert "| warmup | 10 | 50.0" in out and "| ppo | 10 | 100.0" in out and "+50.0" in out
    assert "reach-v3" not in out.split("reproduce:")[0]


def test_tasks_names_a_folder_without_those_tasks(tmp_path, capsys):
    a = write_eval(tmp_path / "a", {"reach-v3": [1] * 4})
    b = write_eval(tmp_path / "b", {"push-v3": [1] * 4})
    assert cli_main([f"bc={a}", f"ppo={b}", "--tasks", "push-v3"]) == 2
    err = capsys.readouterr().err
    assert f"{a}/eval_info.json holds no episodes of --tasks ['push-v3']" in err and "reach-v3" in err


def test_tasks_refuses_a_name_no_folder_holds(tmp_path, capsys):
    a = write_eval(tmp_path / "a", {"reach-v3": [1] * 4, "peg-insert-side-v3": [0] * 4})
    assert cli_main([f"bc={a}", "--tasks", "reach-v3,peg-insert-side"]) == 2  # a misspelt second name
    err = capsys.readouterr().err
    assert "['peg-insert-side'], which no folder holds" in err and "peg-insert-side-v3" in err


def test_tasks_drops_the_reasoning_of_a_folder_it_cuts_and_keeps_a_whole_one(tmp_path, capsys):
    both = write_eval(tmp_path / "both", {"reach-v3": [1, 1], "push-v3": [0, 1]})
    info = json.loads((tmp_path / "both" / "eval_info.json").read_text())
    info["ava"] = {"mean_reasoning_steps": 2.0, "control_steps": 10, "latency_ms": {"p50": 3.0}}
    (tmp_path / "both" / "eval_info.json").write_text(json.dumps(info))
    assert cli_main([f"gate={both}", "--tasks", "reach-v3,push-v3"]) == 0
    assert "| 2.00 iterations | 3.00 |" in capsys.readouterr().out  # nothing cut: the report stands
    assert cli_main([f"gate={both}", "--tasks", "reach-v3"]) == 0
    out = capsys.readouterr().out
    assert "| gate | 2 | 100.0" in out and "2.00 iterations" not in out  # the report covered push too


def test_plus_joins_the_folders_of_one_seed_and_differences_get_an_interval_over_seeds(tmp_path, capsys):
    def write(name, ok, first_seed):  # one evaluation set: episode seeds first_seed..
        folder = tmp_path / name
        folder.mkdir()
        metrics = {"successes": ok, "seeds": list(range(first_seed, first_seed + len(ok)))}
        (folder / "eval_info.json").write_text(json.dumps({"per_task": {"peg-insert-side-v3": metrics}}))
        return str(folder)

    # two training seeds, each evaluated on two sets; rl gains 2/8 = +25 points on seed 0 and 4/8 = +50 on seed 1
    bc = [write(f"bc{s}{e}", [1, 0, 0, 0], 10_000 + 100 * e) for s in (0, 1) for e in (0, 1)]
    rl = [
        write("rl00", [1, 1, 0, 0], 10_000),
        write("rl01", [1, 1, 0, 0], 10_100),
        write("rl10", [1, 1, 1, 0], 10_000),
        write("rl11", [1, 1, 1, 0], 10_100),
    ]
    spec = lambda label, d: f"{label}={d[0]}+{d[1]},{d[2]}+{d[3]}"  # noqa: E731
    assert cli_main([spec("bc", bc), spec("rl", rl)]) == 0
    out = capsys.readouterr().out
    assert "vs bc over seeds (95% t)" in out
    rl_row = next(line for line in out.splitlines() if line.startswith("| rl |"))
    cells = [c.strip() for c in rl_row.strip("|").split("|")]
    assert cells[1] == "16" and cells[2].startswith("62.5")  # 10 of 16 episodes pooled
    assert cells[3].startswith("62.5 (")  # per-seed rates 50 and 75
    assert cells[4].startswith("+37.5")  # pooled over the 16 pairs
    # over the two seeds' differences (+25, +50): mean +37.5, t(1) half-width 12.706 * 17.68 / sqrt(2) = 158.8
    assert cells[5] == "+37.5 (-100.0 to +100.0)"
    # four unjoined folders are four seeds: the same pooled figure, a t-interval over four differences
    assert cli_main([f"bc={','.join(bc)}", f"rl={','.join(rl)}"]) == 0
    rl_row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| rl |"))
    cells = [c.strip() for c in rl_row.strip("|").split("|")]
    assert cells[4].startswith("+37.5") and cells[5].startswith("+37.5 (+") and cells[5] != "+37.5 (-100.0 to +100.0)"


def test_rows_joined_into_seeds_differently_are_refused(tmp_path, capsys):
    a, c = (write_eval(tmp_path / n, {"reach-v3": [1, 0]}) for n in "ac")
    b, d = (write_eval(tmp_path / n, {"push-v3": [1, 0]}) for n in "bd")  # other episodes than a's: a+b is one seed
    assert cli_main([f"bc={a}+{b}", f"rl={c},{d}"]) == 2
    assert "joined into seeds differently" in capsys.readouterr().err
    assert cli_main([f"bc={a}+{c}", f"rl={d}"]) == 2  # the same episodes twice in one seed
    assert "repeats episodes" in capsys.readouterr().err
    assert cli_main(["bc=+", f"rl={c}"]) == 2  # a seed without folders
    assert "expected LABEL=DIR" in capsys.readouterr().err


def test_won_and_lost_episodes_count_the_discordant_pairs(tmp_path, capsys):
    # same rate (50%), but b turns 3 of a's failures into successes and 3 of a's successes into failures
    a = write_eval(tmp_path / "a", {"reach-v3": [1, 1, 1, 1, 1, 0, 0, 0, 0, 0]})
    b = write_eval(tmp_path / "b", {"reach-v3": [0, 0, 0, 1, 1, 1, 1, 1, 0, 0]})
    assert cli_main([f"warmup={a}", f"rl={b}", f"same={a}"]) == 0
    out = capsys.readouterr().out
    assert "episodes won / lost vs warmup" in out
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in out.splitlines() if line.startswith("| ")]
    rows = {row[0]: row for row in cells}
    assert rows["rl"][4].startswith("+0.0") and rows["rl"][6] == "3 / 3"
    assert rows["same"][6] == "0 / 0" and rows["warmup"][6] == "-"
