"""What reasoning costs: `latency` (tab:latency), `threshold` (tab:threshold_sweep), `depth` (tab:depth),
`matched-latency-cot` (tab:compute_matched_cot).

Two latency measurements, each named where it is used: the `avavla bench latency` table (bench_batch1:
one fake observation, the rows' calls interleaved so that machine noise hits them alike) for the latency
table, and batch-1 calls on held-out dataset frames (measure.frame_latency_cells, the compared rows' calls
interleaved frame by frame) wherever the exit gate's decisions matter (a threshold, a CoT budget matched to
AVA-VLA's real steps).
"""

from __future__ import annotations

import numpy as np

from avavla.data.features import PHASES
from avavla.experiments.measure import bench_cell, frame_latency_cell, frame_latency_cells, latent_trace
from avavla.experiments.paper import paper, vs
from avavla.experiments.plots import depth_by_phase, success_bars, tradeoff
from avavla.experiments.runner import Result
from avavla.experiments.tables import (
    claim,
    evaluate_rows,
    finish,
    fmt,
    fmt_diff,
    fmt_rate,
    markdown,
    paired,
    paper_col,
    paper_cols,
    pooled,
    value_claim,
)
from avavla.experiments.variants import ROWS

FRAMES_NOTE = (
    "latency: batch 1, one held-out dataset frame per call, the row's exit rule deciding; the rows' calls "
    "interleaved frame by frame (frame_latency_cells), so that the machine's drift falls on every row alike"
)


def _tokens_written(cell: dict) -> int:
    """Tokens per control step the CoT wrote in an evaluation cell (at least 1)."""
    steps = cell.get("mean_reasoning_steps")
    if steps is None:
        raise ValueError("the CoT evaluation cell has no mean_reasoning_steps; rerun it with today's evaluator")
    return max(1, round(steps))


def _matched_budget_ms(ctx, seed: int) -> float:
    """The explicit CoT's per-call budget at matched latency: AVA-VLA adaptive's mean batch-1 call on held-out
    frames. `latency` and `matched-latency-cot` both use it, so they share the truncated CoT's evaluation."""
    return frame_latency_cell(ctx, ROWS["full"], seed)["mean_ms"]


def _mean_over_seeds(cells: list[dict], key: str) -> float:
    return float(np.mean([c[key] for c in cells]))


def latency(ctx) -> Result:
    """The latency table (direct, no exit, adaptive, explicit CoT full and matched) with each row's success."""
    cot_evals = evaluate_rows(ctx, [ROWS["cot_full"]], n_envs=1)
    # the bench times the CoT writing what it wrote in closed loop, and the matched row at _matched_budget_ms
    tokens = {s: _tokens_written(c) for s, c in zip(ctx.seeds, cot_evals["cot_full"]["cells"])}
    budget = {s: _matched_budget_ms(ctx, s) for s in ctx.seeds}
    benches = {s: bench_cell(ctx, s, tokens[s], budget[s]) for s in ctx.seeds}
    bench_key = {
        "direct": "direct",
        "no_exit": "no_exit",
        "full": "adaptive",
        "cot_full": "cot_full",
        "cot_matched": "cot_matched",
    }
    rows = [ROWS["direct"], ROWS["no_exit"], ROWS["full"]]
    evals = evaluate_rows(ctx, rows) | cot_evals
    matched = [
        ctx.evaluate(
            ROWS["cot_full"].but(key="cot_matched", label="explicit CoT (matched to adaptive)", truncate_ms=budget[s]),
            s,
            n_envs=1,
        )
        for s in ctx.seeds
    ]
    evals["cot_matched"] = {"cells": matched, "rate": pooled(matched)}
    labels = {
        "direct": "direct (depth 1)",
        "no_exit": "w/o early exit (depth K)",
        "full": "AVA-VLA adaptive (gate)",
        "cot_full": "explicit CoT, full reasoning",
        "cot_matched": "explicit CoT, truncated to adaptive's latency",
    }
    figures, table = {}, []
    for key, name in bench_key.items():
        timing = {
            m: float(np.mean([benches[s]["rows"][name][m] for s in ctx.seeds]))
            for m in ("mean_steps", "mean_ms", "p90_ms", "hz")
        }
        rate = evals[key]["rate"]
        figures[key] = {**timing, "success": rate}
        paper = paper_cols(
            "latency", key, {"steps": "steps", "mean_ms": "mean ms", "p90_ms": "P90 ms", "hz": "Hz", "success": "SR"}
        )
        table.append(
            [
                labels[key],
                fmt(timing["mean_steps"]),
                fmt(timing["mean_ms"]),
                fmt(timing["p90_ms"]),
                fmt(timing["hz"], ".1f"),
                fmt_rate(rate),
                paper,
            ]
        )
    ratio = figures["cot_full"]["mean_ms"] / figures["full"]["mean_ms"]
    figures["cot_full_over_adaptive"] = ratio
    figures["bench"] = {
        s: {"cot": b["cot"], "iteration_ms": b["iteration_ms"], "exit_source": b["exit_source"]}
        for s, b in benches.items()
    }
    claims = [
        value_claim(
            "early exit cuts latency against the same model without it",
            vs("latency", "full", "no_exit", "mean_ms", " ms"),
            f"{figures['full']['mean_ms']:.2f} vs {figures['no_exit']['mean_ms']:.2f} ms",
            figures["full"]["mean_ms"] < figures["no_exit"]["mean_ms"],
        ),
        value_claim(
            "explicit CoT is several times slower than adaptive latent reasoning",
            vs("latency", "cot_full", "full", "mean_ms", " ms"),
            f"{ratio:.2f}x",
            ratio > 2.0,
        ),
        claim(
            "early exit costs no success (adaptive against w/o early exit)",
            vs("ablation", "full", "no_exit"),
            paired(ctx, evals["no_exit"]["cells"], evals["full"]["cells"]),
            expect="not_lower",
        ),
    ]
    head = ["row", "steps (iterations or tokens)", "mean ms", "P90 ms", "Hz", "success % (95% CI), episodes", "paper"]
    notes = [
        "timing: `avavla bench latency`'s batch-1 rows (bench_batch1) on the trained full model and the "
        "trained CoT baseline, one intra-op thread, on one fake observation; mean over seeds. The CoT rows "
        "write the tokens per step its closed-loop evaluation wrote (rounded; on the fake observation the decoder "
        "would not stop at <eos>)",
        "the matched CoT row's budget is AVA-VLA adaptive's mean batch-1 call on held-out frames (the budget of "
        "matched-latency-cot); it is evaluated with one env so that the budget is a batch-1 budget",
        "CoT steps are tokens written per control step; AVA-VLA steps are latent iterations",
    ]
    plots = [
        success_bars(
            ctx,
            "latency_success",
            "success of the latency rows",
            ["all tasks"],
            {labels[k]: [evals[k]["rate"]] for k in bench_key},
        )
    ]
    return finish(figures, markdown(head, table), claims, notes, plots, "latency")


def _sweep(ctx, rows) -> tuple[dict, dict]:
    """Success (evaluation) and batch-1 latency (held-out frames) of each row, over seeds."""
    evals = evaluate_rows(ctx, rows)
    per_seed = [frame_latency_cells(ctx, rows, s) for s in ctx.seeds]
    frames = {r.key: [cells[r.key] for cells in per_seed] for r in rows}
    return evals, frames


def threshold(ctx) -> Result:
    """The tau sweep: reasoning iterations, latency and success per exit threshold; a frontier plot."""
    full = ROWS["full"]
    rows = [
        full.but(key=f"tau_{t:.2f}", label=f"tau = {t:.2f}" + (" (no exit)" if t >= 1.0 else ""), tau=t)
        for t in ctx.scale.taus
    ]
    rows.append(full.but(label="calibrated tau (Stage 4)"))  # plotted apart as "calibrated"
    evals, frames = _sweep(ctx, rows)
    ref = next((r.key for r in rows if r.tau is not None and r.tau >= 1.0), None)
    figures, table, points = {}, [], []
    for r in rows:
        rate, ms = evals[r.key]["rate"], _mean_over_seeds(frames[r.key], "mean_ms")
        diff = None if ref in (None, r.key) else paired(ctx, evals[ref]["cells"], evals[r.key]["cells"])
        figures[r.key] = {
            "tau": r.tau,
            "success": rate,
            "mean_ms": ms,
            "vs_no_exit": diff,
            "frame_mean_steps": _mean_over_seeds(frames[r.key], "mean_steps"),
        }
        table.append(
            [
                r.label,
                fmt(rate["mean_reasoning_steps"]),
                fmt(ms),
                fmt_rate(rate),
                fmt_diff(diff),
                paper_cols("threshold", r.key, {"steps": "steps", "mean_ms": "ms", "success": "SR"}),
            ]
        )
        points.append(
            {
                "label": "calibrated" if r.tau is None else f"{r.tau:.2f}",
                "ms": ms,
                "rate": rate,
                "steps": rate["mean_reasoning_steps"] or 0.0,
                "color": "tab:red" if r.tau is None else "tab:blue",
            }
        )
    swept = [figures[r.key] for r in rows if r.tau is not None]
    steps = [f["success"]["mean_reasoning_steps"] for f in swept]
    claims = [
        value_claim(
            "reasoning iterations grow with tau (a smooth frontier)",
            " -> ".join(paper_col("threshold", k, "steps") for k in ("tau_0.30", "tau_1.00"))
            + " steps over tau 0.30 -> 1.00, tab:threshold_sweep",
            " -> ".join(fmt(s) for s in steps),
            bool(np.all(np.diff(steps) >= -1e-9)),
        )
    ]
    if "tau_0.55" in figures and ref:
        claims.append(
            claim(
                "tau = 0.55 loses no success against no exit",
                vs("threshold", "tau_0.55", "tau_1.00"),
                figures["tau_0.55"]["vs_no_exit"],
                expect="not_lower",
            )
        )
    head = [
        "tau",
        "reasoning iterations / step (evaluation)",
        "latency ms (batch 1)",
        "success % (95% CI), episodes",
        "vs no exit (paired, points)",
        "paper",
    ]
    notes = [
        FRAMES_NOTE,
        "tau = 1.00 never exits (g_omega is a sigmoid): K_max iterations",
        "the calibrated row is Stage 4's risk-controlled tau, the one every other experiment's 'gate' rows use",
    ]
    plots = [tradeoff(ctx, "frontier", "tau sweep: success against latency", points)]
    return finish(figures, markdown(head, table), claims, notes, plots, "threshold")


def depth(ctx) -> Result:
    """Fixed reasoning depths against adaptive exit, and the exit depth per task phase (held-out frames)."""
    full = ROWS["full"]
    rows = [
        full.but(key=f"depth_{d}", label=f"{d}" + (" (direct)" if d == 1 else ""), depth=d) for d in ctx.scale.depths
    ] + [full.but(key="adaptive", label="adaptive (gate)")]
    evals, frames = _sweep(ctx, rows)
    figures, table = {}, []
    for r in rows:
        rate, ms = evals[r.key]["rate"], _mean_over_seeds(frames[r.key], "mean_ms")
        diff = None if r.key == "adaptive" else paired(ctx, evals[r.key]["cells"], evals["adaptive"]["cells"])
        figures[r.key] = {"depth": r.depth, "success": rate, "mean_ms": ms, "adaptive_minus_this": diff}
        table.append(
            [
                r.label,
                fmt_rate(rate),
                fmt(ms),
                fmt(rate["mean_reasoning_steps"]),
                fmt_diff(diff),
                paper_col("depth", r.key),
                paper_col("depth", r.key, "mean_ms"),
            ]
        )
    phases = _phase_depths(ctx)
    figures["exit_depth_by_phase"] = phases
    fixed = [r for r in rows if r.key != "adaptive"]
    best = max(fixed, key=lambda r: (evals[r.key]["rate"]["pc_success"], -figures[r.key]["mean_ms"]))
    reach = phases["phases"].get("reach", {}).get("mean_exit_depth")
    later = [p["mean_exit_depth"] for name, p in phases["phases"].items() if name != "reach" and p["frames"]]
    on_paper = paper("depth", best.key, "success") is not None
    claims = [
        claim(
            f"adaptive matches the best fixed depth ({best.label})",
            vs("depth", "adaptive", best.key) if on_paper else "no such depth in tab:depth",
            figures[best.key]["adaptive_minus_this"],
            expect="not_lower",
        ),
        value_claim(
            f"adaptive is faster than the best fixed depth ({best.label})",
            vs("depth", "adaptive", best.key, "mean_ms", " ms") if on_paper else "no such depth in tab:depth",
            f"{figures['adaptive']['mean_ms']:.2f} vs {figures[best.key]['mean_ms']:.2f} ms",
            figures["adaptive"]["mean_ms"] < figures[best.key]["mean_ms"],
        ),
    ]
    if reach is not None and later:
        half = phases["max_depth"] / 2  # the paper's ">= 5" of its 10 iterations
        claims.append(
            value_claim(
                f"early exits while reaching (<= 2 iterations), deep reasoning in manipulation phases (>= {half:g}, "
                "half of K_max)",
                "<= 2 steps reaching, >= 5 of 10 manipulating",
                f"mean exit depth reach {reach:.2f}, grasp/move/place {np.mean(later):.2f}",
                reach <= 2.0 and float(np.mean(later)) >= half,
            )
        )
    phase_table = markdown(
        ["phase", "held-out frames", "mean exit depth", "exits at <= 2", "exits at >= 5"],
        [
            [name, p["frames"], fmt(p["mean_exit_depth"]), fmt(p["share_le_2"], ".0%"), fmt(p["share_ge_5"], ".0%")]
            for name, p in phases["phases"].items()
        ],
    )
    head = [
        "max depth",
        "success % (95% CI), episodes",
        "latency ms (batch 1)",
        "reasoning iterations / step",
        "adaptive minus this (paired, points)",
        "paper SR",
        "paper ms",
    ]
    notes = [
        FRAMES_NOTE,
        f"exit depths per phase: the full model's gate (tau {phases['tau']:.3g}) on held-out "
        "frames, phases from the dataset's label.phase (data/labels.py: hindsight, from privileged state)",
        "depths above K_max run iterations the model was never trained to take (with deep supervision "
        "BC trains depths 1..train_steps)",
    ]
    plots = [
        tradeoff(
            ctx,
            "depth",
            "fixed depth against adaptive",
            [
                {
                    "label": r.label.split(" (")[0],
                    "ms": figures[r.key]["mean_ms"],
                    "rate": evals[r.key]["rate"],
                    "steps": evals[r.key]["rate"]["mean_reasoning_steps"] or 0.0,
                    "color": "tab:red" if r.key == "adaptive" else "tab:blue",
                }
                for r in rows
            ],
        ),
        depth_by_phase(ctx, "exit_depth_by_phase", phases["histogram"], phases["max_depth"]),
    ]
    return finish(figures, markdown(head, table) + "\n\n" + phase_table, claims, notes, plots, "depth")


def _phase_depths(ctx) -> dict:
    """Exit depth histogram per task phase of the full model's held-out frames, pooled over seeds."""

    def compute(seed):
        def run(folder):
            trace = latent_trace(ctx, "full", seed, "val")
            return {
                "exit_depth": trace["exit_depth"].tolist(),
                "phase": trace["label.phase"].tolist(),
                "tau": float(trace["tau"]),
                "max_depth": int(trace["scores"].shape[1]),
            }

        return ctx.cell(
            "exit_depths", {"checkpoint": ctx.checkpoint("full", seed).key, "frames": ctx.scale.frames}, run
        )

    cells = [compute(s) for s in ctx.seeds]
    depth = np.concatenate([c["exit_depth"] for c in cells])
    phase = np.concatenate([c["phase"] for c in cells])
    hist, out = {}, {}
    for i, name in enumerate(PHASES):
        d = depth[phase == i]
        hist[name] = {int(k): int(v) for k, v in zip(*np.unique(d, return_counts=True))}
        out[name] = {
            "frames": int(len(d)),
            "mean_exit_depth": float(d.mean()) if len(d) else None,
            "share_le_2": float((d <= 2).mean()) if len(d) else None,
            "share_ge_5": float((d >= 5).mean()) if len(d) else None,
        }
    return {"phases": out, "histogram": hist, "tau": cells[0]["tau"], "max_depth": cells[0]["max_depth"]}


def matched_latency_cot(ctx) -> Result:
    """BC, explicit CoT truncated to AVA-VLA's latency, and AVA-VLA: latency and success."""
    full, bc, cot = ROWS["full"], ROWS["bc"], ROWS["cot_full"]
    budget = {s: _matched_budget_ms(ctx, s) for s in ctx.seeds}
    matched = {
        s: cot.but(key="cot_matched", label="explicit CoT, truncated to AVA-VLA's latency", truncate_ms=budget[s])
        for s in ctx.seeds
    }
    cells = {
        "bc": [ctx.evaluate(bc, s) for s in ctx.seeds],
        "cot_matched": [ctx.evaluate(matched[s], s, n_envs=1) for s in ctx.seeds],
        "cot_full": [ctx.evaluate(cot, s, n_envs=1) for s in ctx.seeds],
        "full": [ctx.evaluate(full, s) for s in ctx.seeds],
    }
    timed = [frame_latency_cells(ctx, [bc, matched[s], cot, full], s) for s in ctx.seeds]  # interleaved per seed
    timing = {k: [t[k] for t in timed] for k in ("bc", "cot_matched", "cot_full", "full")}
    labels = {
        "bc": ("BC (depth 1)", "no reasoning"),
        "cot_matched": (matched[ctx.seeds[0]].label, "autoregressive text"),
        "cot_full": ("explicit CoT, full reasoning (reference)", "autoregressive text"),
        "full": ("AVA-VLA (gate)", "latent iterations"),
    }
    figures, table = {}, []
    for key, (label, form) in labels.items():
        rate = pooled(cells[key])
        ms, steps = _mean_over_seeds(timing[key], "mean_ms"), _mean_over_seeds(timing[key], "mean_steps")
        diff = None if key == "full" else paired(ctx, cells[key], cells["full"])
        figures[key] = {"success": rate, "mean_ms": ms, "reasoning_steps": steps, "full_minus_this": diff}
        table.append(
            [
                label,
                form,
                fmt(ms),
                fmt(steps),
                fmt_rate(rate),
                fmt_diff(diff),
                paper_col("matched-latency-cot", key, "mean_ms"),
                paper_col("matched-latency-cot", key),
            ]
        )
    figures["budget_ms"] = budget
    m = figures["cot_matched"]["mean_ms"] / figures["full"]["mean_ms"]
    claims = [
        claim(
            "AVA-VLA above explicit CoT at matched latency",
            vs("matched-latency-cot", "full", "cot_matched"),
            figures["cot_matched"]["full_minus_this"],
        ),
        claim("AVA-VLA above BC", vs("matched-latency-cot", "full", "bc"), figures["bc"]["full_minus_this"]),
        value_claim(
            "the truncated CoT runs within 25% of AVA-VLA's latency",
            vs("matched-latency-cot", "cot_matched", "full", "mean_ms", " ms"),
            f"{m:.2f}x",
            abs(m - 1) <= 0.25,
        ),
    ]
    head = [
        "method",
        "reasoning form",
        "mean latency ms (batch 1)",
        "reasoning steps (iterations or tokens)",
        "success % (95% CI), episodes",
        "full minus this (paired, points)",
        "paper ms",
        "paper SR",
    ]
    notes = [
        FRAMES_NOTE,
        "the CoT budget is AVA-VLA's mean batch-1 latency on the same frames (truncate_ms, encoding "
        "included); CoT rows are evaluated with one env so that the budget is a batch-1 budget",
        "a truncated CoT still pays its floor (encoder, <bos>/<eos> positions, read-out): when that is above "
        "AVA-VLA's whole step, 'matched' cannot be met and the ratio says so",
    ]
    plots = [
        success_bars(
            ctx,
            "matched_latency",
            "at matched latency",
            ["all tasks"],
            {labels[k][0]: [figures[k]["success"]] for k in labels},
        )
    ]
    return finish(figures, markdown(head, table), claims, notes, plots, "matched-latency-cot")
