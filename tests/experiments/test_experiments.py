"""Each of the twelve experiments end to end on the tiny scale (conftest.py): trains what it needs through
the shared cache, evaluates on Meta-World, writes results.json, table.md and plots."""

import dataclasses
import json
import os

import pytest

from avavla.data.features import PHASES
from avavla.experiments import EXPERIMENTS, run_experiment

pytestmark = pytest.mark.sim


def run(name, tiny_scale, out, cache):
    seeds = (0, 1) if name == "seeds" else (0,)
    return run_experiment(EXPERIMENTS[name], tiny_scale, seeds, out, cache, progress=False)


def success_figures(node):
    """Every dict under `node` that reports a success rate."""
    if isinstance(node, dict):
        if "pc_success" in node:
            yield node
        for v in node.values():
            yield from success_figures(v)
    elif isinstance(node, list):
        for v in node:
            yield from success_figures(v)


def check_written(res, out):
    folder = out / res["experiment"]
    saved = json.loads((folder / "results.json").read_text())
    keys = {"command", "git_commit", "machine", "seeds", "suites", "rows", "claims", "notes", "plots", "paper_table"}
    assert keys <= set(saved) and saved["suites"][0] == saved["suite"]
    assert saved["command"].startswith(f"avavla experiment {res['experiment']} ")
    table = (folder / "table.md").read_text()
    assert table.startswith("| ") and "Paper column" in table
    assert saved["plots"], "every experiment draws at least one plot"
    for plot in saved["plots"]:
        data = (folder / plot).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 3000
    for fig in success_figures(saved["rows"]):  # every success figure carries its episode count and interval
        assert fig.get("n_episodes", 0) >= 1 and len(fig.get("ci95") or fig.get("pc_success_ci95")) == 2, fig
    for c in saved["claims"]:
        assert c["verdict"] and c["paper"]
    return saved


CHECKS = {
    "main": lambda r: (
        {"reach-v3/bc", "reach-v3/no_rl", "reach-v3/full"} == set(r["rows"])
        and r["rows"]["reach-v3/full"]["vs_bc"]["n_pairs"] == 1
    ),
    "latency": lambda r: (
        all(
            {"mean_ms", "p90_ms", "hz", "mean_steps", "success"} <= set(r["rows"][k])
            for k in ("direct", "no_exit", "full", "cot_full", "cot_matched")
        )
        and r["rows"]["no_exit"]["mean_steps"] == 6
        and r["rows"]["direct"]["mean_steps"] == 1
    ),
    "ablation": lambda r: (
        set(r["rows"]) == {"bc", "no_rl", "no_smooth", "no_exit", "full"}
        and len(r["claims"]) == 4
        and any(n.startswith("BC (no latent reasoning, depth 1)") and n.endswith("run at depth 1") for n in r["notes"])
        and any(n.startswith("w/o early exit") and n.endswith("run at depth K (no exit)") for n in r["notes"])
    ),
    "threshold": lambda r: (
        {"tau_0.50", "tau_1.00", "full"} <= set(r["rows"])
        and r["rows"]["tau_1.00"]["success"]["mean_reasoning_steps"] == 6
    ),  # tau 1: never exits, K_max iterations
    "depth": lambda r: (
        r["rows"]["depth_1"]["success"]["mean_reasoning_steps"] == 1
        and set(r["rows"]["exit_depth_by_phase"]["phases"]) == set(PHASES)
    ),
    "capacity": lambda r: set(r["rows"]) == {"bc", "bc_latent", "full"},
    "matched-latency-cot": lambda r: (
        r["rows"]["budget_ms"]["0"] > 0
        and r["rows"]["cot_matched"]["reasoning_steps"] <= r["rows"]["cot_full"]["reasoning_steps"]
    ),
    "probes": lambda r: (
        len(r["rows"]["full"]["per_depth"]["ee_mae_cm"]) == 7
        and r["rows"]["bc"]["depth_read"] == 1
        and "chance" in r["rows"]
    ),
    "latent-distance": lambda r: all(
        {"mean", "median", "p95", "near_zero_pc"} <= set(r["rows"][k]) for k in ("no_rl", "full", "no_smooth")
    ),
    "robustness": lambda r: (
        set(r["rows"]) >= {"clean", "lighting", "action_noise", "all shifted"}
        and r["rows"]["lighting"]["label"] == "lighting (severity 2)"
        and r["rows"]["action_noise"]["label"] == "action_noise (severity 2, revision 2)"  # redefined: says so
    ),
    "seeds": lambda r: {"seed_0", "seed_1", "mean"} <= set(r["rows"]) and r["rows"]["mean"]["std"] is not None,
    "transfer": lambda r: (
        {"clean", "action_gain", "all shifted"} <= set(r["rows"]) and any("PROXY" in n for n in r["notes"])
    ),
}


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_experiment_runs_at_tiny_scale(name, tiny_scale, out, cache):
    res = run(name, tiny_scale, out, cache)
    saved = check_written(res, out)
    assert CHECKS[name](saved), json.dumps(saved["rows"], indent=1)[:3000]


def test_rerun_computes_nothing_and_recipes_share_checkpoints(tiny_scale, out, cache):
    run("ablation", tiny_scale, out, cache)  # done already when the parametrised test ran first
    assert run("ablation", tiny_scale, out, cache)["cells_computed"] == 0  # every cell found done
    from avavla.experiments.runner import Context

    ctx = Context(tiny_scale, (0,), out / "ablation", cache, progress=False)
    full, no_smooth = ctx.checkpoint("full", 0), ctx.checkpoint("no_smooth", 0)
    assert full.key != no_smooth.key
    weights = "bc/policy/model.safetensors"  # no_smooth changes warmup and PPO: they share Stage 1
    assert os.path.samefile(full.run / weights, no_smooth.run / weights)  # one BC run, linked into both
    state = json.loads((ctx.checkpoint("no_rl", 0).run / "ppo" / "trainer_state.json").read_text())
    assert state["done"] and "skipped" in state["metrics"]["skipped"]


def test_cli_data_trains_on_the_given_dataset(tiny_scale, out, cache, monkeypatch, capsys):
    from avavla.experiments import SCALES
    from avavla.experiments.cli import cli_main

    # the tiny scale with no dataset of its own: --data gives it the one every other test trained on, so the
    # checkpoints and cells are the ones found in the session's cache and nothing is collected
    monkeypatch.setitem(SCALES, "tiny", dataclasses.replace(tiny_scale, data_root=None))
    argv = ["latent-distance", "--scale", "tiny", "--seeds", "0", "--out", str(out), "--cache", str(cache.root)]
    assert cli_main([*argv, "--data", tiny_scale.data_root, "--no-progress"]) == 0
    saved = json.loads((out / "latent-distance" / "results.json").read_text())
    assert saved["data_root"] == tiny_scale.data_root and saved["command"].endswith(f"--data {tiny_scale.data_root}")
    assert not (cache.root / "data").exists()  # not collected
    with pytest.raises(SystemExit, match="--data: .*is not a dataset.*meta/info.json"):
        cli_main([*argv, "--data", str(out / "nowhere")])
