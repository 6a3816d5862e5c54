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
    assert set(rows) == {"direct", "fixed_3", "fixed_5", "fixed_10", "adaptive", "direct_modules",
                         "fixed_10_modules", "encoder"}
    for name in ("direct", "fixed_3", "fixed_5", "fixed_10", "adaptive", "direct_modules", "fixed_10_modules"):
        assert {"mean_ms", "p50_ms", "p90_ms", "hz", "mean_steps"} <= set(rows[name])
    assert rows["adaptive"]["mean_steps"] == 2.0  # the scheduled exit of a fresh model's gate
    assert set(res["batch32"]["rows"]) == {"dynamic_e2e", "synchronous_e2e", "dynamic_reasoning",
                                           "synchronous_reasoning"}
    assert set(res["ratios"]) >= {"adaptive_over_direct", "iteration_over_encoder", "dynamic_reduction"}
    # the figure is reported; its sign is a timing (a difference of medians over n=4 calls), which a
    # loaded CI machine can flip: performance targets belong in the benchmark, not in this test
    assert math.isfinite(res["batch1"]["iteration_ms_modules"]) and "fused_inference=False" in text
    assert len(res["batch32"]["exit_depths"]) == 32
    assert set(res["meets_target"]) == {"adaptive_over_direct", "iteration_over_encoder", "dynamic_reduction"}


def test_unknown_command_suggests_the_nearest(capsys):
    import pytest

    with pytest.raises(SystemExit, match="did you mean 'bench latency'"):
        main(["bench", "latncy"])
