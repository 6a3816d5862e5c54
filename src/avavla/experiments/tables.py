"""Success figures with their intervals, paired comparisons, claim verdicts, and markdown tables.

Every success figure pools a row's episodes over seeds (95% Wilson interval, the episode count beside
it) and, with two or more seeds, adds the t-interval over per-seed rates. Comparisons between rows pair
episodes (same task, same episode seed, same training seed index) and bootstrap the difference, as
`avavla compare` does; both use its functions.
"""

from __future__ import annotations

import numpy as np

from avavla.evaluation.compare import paired_arrays, paired_diff, t_interval
from avavla.evaluation.schema import wilson
from avavla.experiments.paper import paper_text, tables_of
from avavla.experiments.runner import Result


# ---------------------------------------------------------------------------- figures
def pooled(cells: list[dict], over_seeds: bool = True) -> dict:
    """One row over seeds: evaluation cells (one per seed) -> pooled rate, interval, per-seed rates.
    over_seeds=False pools cells of other conditions too (no t-interval over seeds then)."""
    n = sum(c["n_episodes"] for c in cells)
    k = sum(c["n_success"] for c in cells)
    rates = [c["pc_success"] for c in cells]
    t95 = t_interval(rates) if over_seeds else None
    steps = [c["mean_reasoning_steps"] for c in cells if c.get("mean_reasoning_steps") is not None]
    return {
        "pc_success": 100.0 * k / n,
        "n_episodes": n,
        "n_success": k,
        "ci95": list(wilson(k, n)),
        "per_seed": rates if over_seeds else None,
        "seeds_t95": None if t95 is None else list(t95),
        "mean_reasoning_steps": float(np.mean(steps)) if steps else None,
        "per_task": _mean_dicts([c["per_task"] for c in cells]),
        "per_group": _mean_dicts([c["per_group"] for c in cells]),
    }


def _mean_dicts(dicts: list[dict]) -> dict:
    return {k: float(np.mean([d[k] for d in dicts if k in d])) for k in dicts[0]} if dicts else {}


def paired(ctx, base: list[dict], other: list[dict]) -> dict:
    """other - base in points over paired episodes (cells in seed order), with a 95% bootstrap interval."""
    a, b = paired_arrays([ctx.run_of(c) for c in base], [ctx.run_of(c) for c in other])
    d, lo, hi = paired_diff(a, b)
    return {"diff": d, "ci95": [lo, hi], "n_pairs": len(a)}


def claim(text: str, paper: str, diff: dict | None, expect: str = "higher", ours: str | None = None) -> dict:
    """A claim of the paper checked on a paired difference: expect "higher" (the paper's row is better) or
    "not_lower" (the paper reports no loss). Without a difference, `ours` states the comparison made."""
    if diff is None:
        return {"claim": text, "paper": paper, "ours": ours, "verdict": "not measured"}
    lo, hi = diff["ci95"]
    n = f"{diff['n_pairs']} paired episodes"
    if expect == "higher":
        verdict = (
            "holds"
            if lo > 0
            else f"does not hold: lower (95% CI below 0, {n})"
            if hi < 0
            else f"not shown: the 95% CI includes 0 ({n})"
        )
    else:
        verdict = (
            f"does not hold: lower (95% CI below 0, {n})"
            if hi < 0
            else f"no loss detected ({'95% CI includes 0' if lo <= 0 else 'higher'}, {n})"
        )
    return {"claim": text, "paper": paper, "ours": ours or fmt_diff(diff), "verdict": verdict, "difference": diff}


def value_claim(text: str, paper: str, ours: str, holds: bool) -> dict:
    """A claim about measured values without an interval (latency ratios, depths by phase)."""
    return {"claim": text, "paper": paper, "ours": ours, "verdict": "holds" if holds else "does not hold"}


# ---------------------------------------------------------------------------- formatting
def fmt_rate(p: dict | None) -> str:
    """'53.3 (43.1-63.3), n=90' [; seeds t95 ...]."""
    if p is None:
        return ""
    lo, hi = p["ci95"]
    text = f"{p['pc_success']:.1f} ({lo:.1f}-{hi:.1f}), n={p['n_episodes']}"
    if p.get("seeds_t95"):
        text += f"; seeds {p['seeds_t95'][0]:.1f}-{p['seeds_t95'][1]:.1f}"
    return text


def fmt_diff(d: dict | None) -> str:
    if d is None:
        return ""
    return f"{d['diff']:+.1f} ({d['ci95'][0]:+.1f} to {d['ci95'][1]:+.1f})"


def fmt(x, spec: str = ".2f") -> str:
    return "" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def markdown(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def paper_col(experiment: str, row: str, metric: str = "success") -> str:
    return paper_text(experiment, row, metric)


def paper_cols(experiment: str, row: str, metrics: dict[str, str]) -> str:
    """Paper values in one cell after their names: {"steps": "steps", "mean_ms": "ms"} -> "steps 2.3, ms 145"."""
    return ", ".join(f"{name} {text}" for m, name in metrics.items() if (text := paper_text(experiment, row, m)))


def claims_md(claims: list[dict]) -> str:
    if not claims:
        return ""
    lines = ["", "Claims of the paper, checked here:", ""]
    lines += [f"- {c['claim']} (paper: {c['paper']}; here: {c['ours']}): **{c['verdict']}**" for c in claims]
    return "\n".join(lines)


def notes_md(notes: list[str], tables: list[str]) -> str:
    lines = [""]
    if tables:
        lines.append(
            "Paper column: " + ", ".join(f"`{t}`" for t in tables) + " in *Think Less, Act Early* (LIBERO / "
            "CALVIN, A100, OpenVLA-OFT backbone): compare directions, not levels."
        )
    lines += [f"- {n}" for n in notes]
    return "\n".join(lines)


def evaluate_rows(ctx, rows, suite=None, perturbations: tuple = (), n_envs: int | None = None) -> dict[str, dict]:
    """{row key: {"cells": one evaluation cell per seed, "rate": pooled over them}}."""
    out = {}
    for row in rows:
        cells = [ctx.evaluate(row, seed, suite, perturbations, n_envs) for seed in ctx.seeds_of(suite)]
        out[row.key] = {"cells": cells, "rate": pooled(cells)}
    return out


def finish(figures: dict, table: str, claims: list[dict], notes: list[str], plots: list, experiment: str) -> Result:
    """The experiment's Result: its table followed by the claims checked and the notes."""
    plots = [p for p in plots if p]
    if not plots:
        notes = [*notes, "no plots: matplotlib is missing (pip install 'avavla[plot]')"]
    text = table + "\n" + claims_md(claims) + "\n" + notes_md(notes, tables_of(experiment))
    return Result(figures, text, claims, notes, plots)
