"""Success tables: `main` (tab:sota_exps), `ablation` (tab:ablation), `capacity` (tab:capacity_control),
`seeds` (tab:seeds). Rows are variants of the pipeline (variants.py), evaluated on the same held-out
episode seeds and compared pairwise."""

from __future__ import annotations

import numpy as np

from avavla.experiments.measure import frame_latency_cell
from avavla.experiments.paper import PUBLISHED_MT50, vs
from avavla.experiments.plots import success_bars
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
    pooled,
)
from avavla.experiments.variants import MAX_DEPTH, RECIPES, ROWS

K_NOTE = (
    "depth K = the model's K_max (config.max_steps); 'gate' rows exit when g_omega(z) > the tau that "
    "Stage 4 certified (Learn-then-Test risk control, training/risk.py), which may differ from the paper's 0.55"
)


def group_mean(per_group: dict[str, float]) -> float | None:
    """The unweighted mean over difficulty groups (the figure published MT50 tables report); None for one group."""
    return float(np.mean(list(per_group.values()))) if len(per_group) > 1 else None


def groups_text(per_group: dict[str, float]) -> str:
    """Groups in difficulty order, then their mean: "easy 94, medium 66, hard 62, very hard 70; mean of groups 73.1"."""
    from avavla.envs.suites import GROUPS

    order = list(GROUPS)
    ranked = sorted(per_group.items(), key=lambda gv: order.index(gv[0]) if gv[0] in order else len(order))
    text = ", ".join(f"{g.replace('_', ' ')} {v:.0f}" for g, v in ranked)
    mean = group_mean(per_group)
    return text if mean is None else f"{text}; mean of groups {mean:.1f}"


def published_rows(suite: str) -> list[list[str]]:
    """Rows of the published MT50 results beside ours (only the mean of groups; other cells empty)."""
    if suite != "mt50":
        return []
    return [[suite, f"published: {name}", "", "", f"mean of groups {v:.1f}", "", ""] for name, v in PUBLISHED_MT50]


def main(ctx) -> Result:
    """BC, BC + latent (no RL) and full AVA-VLA on every suite of the scale, with reasoning iterations."""
    rows = [ROWS["bc"], ROWS["no_rl"], ROWS["full"]]
    figures, table, claims, plots = {}, [], [], []
    for suite in ctx.scale.suites:
        evals = evaluate_rows(ctx, rows, suite)
        diffs = {r.key: paired(ctx, evals["bc"]["cells"], evals[r.key]["cells"]) for r in rows[1:]}
        for r in rows:
            rate = evals[r.key]["rate"]
            figures[f"{suite.suite}/{r.key}"] = {
                **rate,
                "group_mean": group_mean(rate["per_group"]),
                "vs_bc": diffs.get(r.key),
            }
            table.append(
                [
                    suite.suite,
                    r.label,
                    fmt(rate["mean_reasoning_steps"]),
                    fmt_rate(rate),
                    groups_text(rate["per_group"]),
                    fmt_diff(diffs.get(r.key)),
                    paper_col("main", r.key),
                ]
            )
        table += published_rows(suite.suite)
        claims.append(
            claim(
                f"full AVA-VLA above BC without latent reasoning ({suite.suite})",
                vs("ablation", "full", "bc"),
                diffs["full"],
            )
        )
        claims.append(
            claim(
                f"full AVA-VLA above BC + latent without RL ({suite.suite})",
                vs("ablation", "full", "no_rl"),
                paired(ctx, evals["no_rl"]["cells"], evals["full"]["cells"]),
            )
        )
        tasks = list(evals["full"]["rate"]["per_task"])
        plots.append(
            success_bars(
                ctx,
                f"success_{suite.suite}",
                f"{suite.suite}: success",
                ["all tasks"],
                {r.label: [evals[r.key]["rate"]] for r in rows},
            )
        )
        if len(tasks) > 1:
            plots.append(_per_task_plot(ctx, suite.suite, {r.label: evals[r.key]["cells"] for r in rows}))
    head = [
        "suite",
        "policy",
        "reasoning iterations / step",
        "success % (95% CI), episodes",
        "per group",
        "vs BC (paired, points)",
        "paper (LIBERO avg)",
    ]
    notes = [f"{r.label}: {RECIPES[r.recipe].about}" for r in rows] + [K_NOTE]
    notes += [
        f"{s.suite}: training seeds {', '.join(map(str, s.seeds))} (the other suites': "
        f"{', '.join(map(str, ctx.seeds))})"
        for s in ctx.scale.suites
        if s.seeds not in (None, ctx.seeds)
    ]
    if any(published_rows(s.suite) for s in ctx.scale.suites):
        notes.append(
            "published rows: Meta-World MT50 under LeRobot's protocol (corner2 only, 10 episodes per task, success "
            "at any step), pretrained VLMs trained on lerobot/metaworld_mt50; ours train from scratch on our own DART "
            "demonstrations with the recipe's cameras: the same tasks, success rule and episode count, not the same "
            "data. Compare the mean of groups"
        )
    return finish(figures, markdown(head, table), claims, notes, plots, "main")


def _per_task_plot(ctx, suite: str, cells: dict[str, list[dict]]) -> str | None:
    """Success per task, mean over seeds (per-task episode counts are small: see the pooled bars). Up to 16
    tasks stand side by side; more (MT50) lie one per row, ordered by difficulty group, so the figure stays
    readable at any suite size."""
    from avavla.envs.suites import GROUPS, task_group
    from avavla.experiments.plots import _save

    def draw(plt):
        tasks = list(next(iter(cells.values()))[0]["per_task"])
        n_seeds = len(next(iter(cells.values())))  # one cell per training seed of this suite
        title = f"{suite}: {ctx.scale.eval_episodes} episodes x {n_seeds} {'seed' if n_seeds == 1 else 'seeds'} per bar"
        width = 0.8 / len(cells)
        one_per_row = len(tasks) > 16
        if not one_per_row:
            fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(tasks) * len(cells)), 3.6))
            for i, (label, cs) in enumerate(cells.items()):
                ys = [np.mean([c["per_task"][t] for c in cs]) for t in tasks]
                ax.bar(np.arange(len(tasks)) + i * width, ys, width, label=label)
            ax.set_xticks(
                np.arange(len(tasks)) + 0.4 - width / 2,
                [t.removesuffix("-v3") for t in tasks],
                rotation=45,
                ha="right",
                fontsize=7,
            )
            ax.set_ylabel("success (%)")  # the count goes in the title: a long axis label is cut off at this height
            ax.set_ylim(0, 105)
        else:
            order = list(GROUPS)
            tasks.sort(key=lambda t: (order.index(task_group(t)), t))
            fig, ax = plt.subplots(figsize=(7.5, 1.2 + 0.07 * len(tasks) * len(cells)))
            for i, (label, cs) in enumerate(cells.items()):
                xs = [np.mean([c["per_task"][t] for c in cs]) for t in tasks]
                ax.barh(np.arange(len(tasks)) + i * width, xs, width, label=label)
            ax.set_yticks(
                np.arange(len(tasks)) + 0.4 - width / 2,
                [f"{t.removesuffix('-v3')} ({task_group(t).replace('_', ' ')})" for t in tasks],
                fontsize=6,
            )
            ax.invert_yaxis()  # easy first, from the top
            ax.set_xlabel("success (%)")
            ax.set_xlim(0, 105)
            ax.margins(y=0.005)
        # one task per row: the legend sits between the title and the first row, clear of the bars
        legend = {"loc": "lower center", "bbox_to_anchor": (0.5, 1.0), "ncol": len(cells)} if one_per_row else {}
        ax.legend(fontsize=7, frameon=not legend, **legend)
        ax.set_title(title, fontsize=9, pad=16 if legend else 6)
        return fig

    return _save(ctx, f"per_task_{suite}", draw)


def _run_at(row) -> str:
    """How a row runs its checkpoint, for the notes: at a fixed depth, or by the exit rule."""
    if row.depth is None:
        return ", run with the calibrated exit gate"
    return ", run at depth K (no exit)" if row.depth == MAX_DEPTH else f", run at depth {row.depth}"


def ablation(ctx) -> Result:
    """w/o latent reasoning, w/o RL denoising, w/o smoothness, w/o early exit, against the full model."""
    rows = [ROWS[k] for k in ("bc", "no_rl", "no_smooth", "no_exit", "full")]
    evals = evaluate_rows(ctx, rows)
    full = evals["full"]["cells"]
    diffs = {r.key: paired(ctx, evals[r.key]["cells"], full) for r in rows[:-1]}  # full - variant
    figures = {r.key: {**evals[r.key]["rate"], "full_minus_this": diffs.get(r.key)} for r in rows}
    latent = {"bc": "no", "no_rl": "yes", "no_smooth": "yes", "no_exit": "yes", "full": "yes"}
    table = [
        [
            r.label,
            latent[r.key],
            fmt(evals[r.key]["rate"]["mean_reasoning_steps"]),
            fmt_rate(evals[r.key]["rate"]),
            fmt_diff(diffs.get(r.key)),
            paper_col("ablation", r.key),
        ]
        for r in rows
    ]
    claims = [
        claim(
            f"full above {r.label}",
            vs("ablation", "full", r.key),
            diffs[r.key],
            expect="not_lower" if r.key == "no_exit" else "higher",
        )
        for r in rows[:-1]
    ]
    claims[-1]["claim"] = "early exit costs no success (full against w/o early exit)"
    plots = [success_bars(ctx, "ablation", "ablations", ["all tasks"], {r.label: [evals[r.key]["rate"]] for r in rows})]
    head = [
        "variant",
        "latent reasoning",
        "reasoning iterations / step",
        "success % (95% CI), episodes",
        "full minus this (paired, points)",
        "paper (LIBERO SR)",
    ]
    notes = [f"{r.label}: {RECIPES[r.recipe].about}{_run_at(r)}" for r in rows] + [K_NOTE]
    return finish(figures, markdown(head, table), claims, notes, plots, "ablation")


def capacity(ctx) -> Result:
    """The capacity-matched BC latent module (same backbone, same latent depth, no RL) against the full model."""
    rows = [ROWS["bc"], ROWS["bc_latent"], ROWS["full"]]
    evals = evaluate_rows(ctx, rows)
    diffs = {r.key: paired(ctx, evals["bc_latent"]["cells"], evals[r.key]["cells"]) for r in (rows[0], rows[2])}
    marks = {"bc": ("yes", "no", "no"), "bc_latent": ("yes", "yes", "no"), "full": ("yes", "yes", "yes")}
    table = [
        [
            r.label,
            *marks[r.key],
            fmt(evals[r.key]["rate"]["mean_reasoning_steps"]),
            fmt_rate(evals[r.key]["rate"]),
            fmt_diff(diffs.get(r.key)),
            paper_col("capacity", r.key),
        ]
        for r in rows
    ]
    figures = {r.key: {**evals[r.key]["rate"], "vs_bc_latent": diffs.get(r.key)} for r in rows}
    claims = [
        claim(
            "full AVA-VLA above the capacity-matched BC latent module",
            vs("capacity", "full", "bc_latent"),
            diffs["full"],
        )
    ]
    plots = [
        success_bars(
            ctx, "capacity", "capacity-matched", ["all tasks"], {r.label: [evals[r.key]["rate"]] for r in rows}
        )
    ]
    head = [
        "method",
        "same backbone",
        "same latent depth",
        "POMDP + RL denoising",
        "reasoning iterations / step",
        "success % (95% CI), episodes",
        "vs BC latent module (paired, points)",
        "paper (LIBERO SR)",
    ]
    notes = [
        "BC (depth 1) is the OpenVLA-OFT row's analogue: the same encoder and action head without latent depth",
        "the BC latent module is the w/o-RL checkpoint (BC + latent warmup, PPO skipped) run at depth K, the "
        "full model's K_max",
        K_NOTE,
    ]
    return finish(figures, markdown(head, table), claims, notes, plots, "capacity")


def seeds(ctx) -> Result:
    """The full model over training seeds: success and batch-1 latency per seed, mean +- std."""
    row = ROWS["full"]
    cells = {s: ctx.evaluate(row, s) for s in ctx.seeds}
    latency = {s: frame_latency_cell(ctx, row, s) for s in ctx.seeds}
    rates = [cells[s]["pc_success"] for s in ctx.seeds]
    ms = [latency[s]["mean_ms"] for s in ctx.seeds]
    spread = lambda xs: float(np.std(xs, ddof=1)) if len(xs) > 1 else None  # noqa: E731
    figures = {
        f"seed_{s}": {
            "pc_success": cells[s]["pc_success"],
            "n_episodes": cells[s]["n_episodes"],
            "ci95": cells[s]["pc_success_ci95"],
            "mean_ms": latency[s]["mean_ms"],
            "mean_reasoning_steps": cells[s]["mean_reasoning_steps"],
        }
        for s in ctx.seeds
    }
    figures["mean"] = {
        **pooled(list(cells.values())),
        "mean_over_seeds": float(np.mean(rates)),
        "std": spread(rates),
        "mean_ms": float(np.mean(ms)),
        "mean_ms_std": spread(ms),
        "n_seeds": len(ctx.seeds),
    }
    table = [
        [
            str(s),
            f"{cells[s]['pc_success']:.1f} ({cells[s]['pc_success_ci95'][0]:.1f}-"
            f"{cells[s]['pc_success_ci95'][1]:.1f}), n={cells[s]['n_episodes']}",
            fmt(latency[s]["mean_ms"]),
            fmt(cells[s]["mean_reasoning_steps"]),
            paper_col("seeds", f"seed_{s}"),
            paper_col("seeds", f"seed_{s}", "mean_ms"),
        ]
        for s in ctx.seeds
    ]
    table.append(
        [
            "mean +- std",
            f"{np.mean(rates):.1f} +- {fmt(spread(rates), '.2f') or '-'}",
            f"{np.mean(ms):.2f} +- {fmt(spread(ms), '.2f') or '-'}",
            "",
            f"{paper_col('seeds', 'mean')} +- {paper_col('seeds', 'std')}",
            f"{paper_col('seeds', 'mean', 'mean_ms')} +- {paper_col('seeds', 'std', 'mean_ms')}",
        ]
    )
    table.append(["all seeds pooled", fmt_rate(figures["mean"]), "", "", "", ""])
    head = [
        "seed",
        "success % (95% CI), episodes",
        "mean latency ms (batch 1, held-out frames)",
        "reasoning iterations / step",
        "paper SR",
        "paper latency ms",
    ]
    notes = [
        "each seed trains every stage again (initialisation, data order, split, rollouts) and evaluates on its "
        "own held-out episode seeds",
        "latency: the calibrated gate deciding on held-out dataset frames, one "
        "frame per call (measure.frame_latency_cell)",
    ]
    plots = [
        success_bars(
            ctx,
            "seeds",
            "full model per training seed",
            [f"seed {s}" for s in ctx.seeds],
            {
                "full": [
                    {
                        "pc_success": cells[s]["pc_success"],
                        "ci95": cells[s]["pc_success_ci95"],
                        "n_episodes": cells[s]["n_episodes"],
                    }
                    for s in ctx.seeds
                ]
            },
        )
    ]
    return finish(figures, markdown(head, table), [], notes, plots, "seeds")
