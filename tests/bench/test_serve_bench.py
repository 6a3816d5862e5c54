"""Smoke run of `avavla bench serve` with a tiny budget: both configurations measured, ratios reported."""

import json

import pytest

from avavla.cli import main

pytest.importorskip("websockets")


def test_bench_serve_cli_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "serve.json"
    assert main(["bench", "serve", "--preset", "tiny", "--clients", "2", "--seconds", "0.5", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "cross-client batching: throughput x" in text and "reproduce: avavla bench serve" in text
    res = json.loads(out.read_text())
    for name in ("alone", "batched"):
        assert res[name]["requests"] > 0 and res[name]["p50_ms"] > 0
    assert res["alone"]["mean_batch_size"] == 1.0  # max_batch=1 never batches
    assert res["throughput_ratio"] > 0
