"""Smoke run of `avavla bench latency` with a tiny budget: every figure present under stable keys."""

import json
import math

from avavla.cli import main


def test_bench_latency_cli_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "lat.json"
    assert main(["bench", "latency", "--preset", "tiny", "--n", "4", "--warmup", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "dynamic batching cuts" in text and "reproduce: avavla bench latency" in text
    res = json.loads(out.read_text())
    rows = res["batch1"]["rows"]
    assert set(rows) == {
        "direct",
        "fixed_3",
        "fixed_5",
        "fixed_10",
        "adaptive",
        "direct_modules",
        "fixed_10_modules",
        "encoder",
        "cot_full",
        "cot_matched",
        "cot_0",
    }
    for name in (
        "direct",
        "fixed_3",
        "fixed_5",
        "fixed_10",
        "adaptive",
        "direct_modules",
        "fixed_10_modules",
        "cot_full",
        "cot_matched",
        "cot_0",
    ):
        assert {"mean_ms", "p50_ms", "p90_ms", "hz", "mean_steps"} <= set(rows[name])
    assert rows["adaptive"]["mean_steps"] == 2.0  # the scheduled exit of a fresh model's gate
    # a fresh CoT decoder writes the scheduled count; truncated to the adaptive latency it writes fewer
    cot = res["batch1"]["cot"]
    assert rows["cot_full"]["mean_steps"] == cot["tokens_full"] > 0 and rows["cot_0"]["mean_steps"] == 0
    assert rows["cot_matched"]["mean_steps"] <= cot["tokens_full"] and cot["token_source"].startswith("schedule")
    assert {"ms_per_token", "matched_budget_ms"} <= set(cot) and "tokens per step" in text
    assert set(res["batch32"]["rows"]) == {
        "dynamic_e2e",
        "synchronous_e2e",
        "dynamic_reasoning",
        "synchronous_reasoning",
    }
    assert set(res["ratios"]) >= {
        "adaptive_over_direct",
        "iteration_over_encoder",
        "dynamic_reduction",
        "cot_full_over_adaptive",
        "cot_matched_over_adaptive",
    }
    # the figure is reported; its sign is a timing (a difference of medians over n=4 calls), which a
    # loaded CI machine can flip: performance targets belong in the benchmark, not in this test
    assert math.isfinite(res["batch1"]["iteration_ms_modules"]) and "fused_inference=False" in text
    assert len(res["batch32"]["exit_depths"]) == 32
    assert set(res["meets_target"]) == {
        "adaptive_over_direct",
        "iteration_over_encoder",
        "dynamic_reduction",
        "cot_full_over_adaptive",
    }
    load = res["machine"]["load"]
    assert load["cpu_s"] > 0 and load["wall_s"] > 0 and load["cores"] >= 1 and "machine: load average" in text


def test_load_description_says_when_the_machine_was_shared():
    from avavla.bench.latency import describe_load

    base = {"cores": 2, "wall_s": 10.0, "cpu_s": 9.0, "cpu_over_wall": 0.9, "threads": 1}
    assert "LOADED" in describe_load(base | {"loadavg_1min_start": 3.5, "loadavg_1min_end": 3.9})
    assert "quiet" in describe_load(base | {"loadavg_1min_start": 0.2, "loadavg_1min_end": 1.0})


def test_unknown_command_suggests_the_nearest(capsys):
    import pytest

    with pytest.raises(SystemExit, match="did you mean 'bench latency'"):
        main(["bench", "latncy"])


def test_matched_cot_row_runs_at_a_given_budget():
    import pytest

    from avavla.bench.latency import bench_batch1, fresh_cot
    from avavla.config import AVAConfig
    from avavla.policy import AVAPolicy

    policy = AVAPolicy(AVAConfig.preset("tiny")).eval()
    cot, tokens = fresh_cot(policy, 3)

    def matched(budget_ms):
        res = bench_batch1(policy, 3, 1, 2, False, cot.eval(), tokens, depths=(3,), cot_budget_ms=budget_ms)
        return res["cot"], res["rows"]["cot_matched"]["mean_steps"]

    info, written = matched(1e-6)  # spent before the first token
    assert info["matched_budget_ms"] == 1e-6 and info["budget_source"] == "given" and written == 0
    info, written = matched(1e6)  # room for every scheduled token
    assert info["matched_budget_ms"] == 1e6 and written == info["tokens_full"] == 3
    with pytest.raises(ValueError, match="cot_budget_ms=0.0: give a positive budget"):
        matched(0.0)
