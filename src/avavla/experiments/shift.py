"""Success under shift: `robustness` (tab:robustness, the 7 LIBERO+ dimensions as env perturbations) and
`transfer` (tab:transfer, a stated proxy: embodiment changes applied at evaluation, envs/perturbations.py).

Every condition evaluates every row on the same episode seeds, so rows are paired within a condition,
and the pooled "all perturbed" row pairs every condition's episodes at once."""

from __future__ import annotations

from avavla.experiments.paper import paper, vs
from avavla.experiments.plots import success_bars
from avavla.experiments.runner import Result
from avavla.experiments.tables import claim, finish, fmt_diff, fmt_rate, markdown, paired, paper_col, pooled
from avavla.experiments.variants import ROWS

PROXY_NOTE = (
    "transfer is a PROXY: Meta-World has one arm (Sawyer), so nothing here is a second robot. The "
    "policy meets another embodiment's kinematics and controller through its actions: action_gain "
    "scales the xyz displacement by 1 - 0.1 s, action_rotation turns it by 6 s degrees about the vertical, "
    "control_rate holds each action for 1 + s simulator steps (s = severity)"
)


def _conditions(ctx, rows, conditions: dict[str, tuple]) -> dict[str, dict[str, list[dict]]]:
    """{condition: {row key: one evaluation cell per seed}}; conditions map a name to its perturbations."""
    return {
        name: {r.key: [ctx.evaluate(r, s, perturbations=perturbs) for s in ctx.seeds] for r in rows}
        for name, perturbs in conditions.items()
    }


def _shift_table(ctx, rows, cells, labels: dict[str, str], experiment: str, paper_rows: dict[str, str]):
    """Rows = conditions (+ pooled over the shifted ones), columns = policies, then paired full - others."""
    others = [r for r in rows if r.key != "full"]
    shifted = [c for c in cells if c != "clean"]
    pooled_cells = {r.key: [c for name in shifted for c in cells[name][r.key]] for r in rows}
    figures, table = {}, []
    for name in [*cells, "all shifted"]:
        by_row = pooled_cells if name == "all shifted" else cells[name]
        rates = {r.key: pooled(by_row[r.key], over_seeds=name != "all shifted") for r in rows}
        diffs = {r.key: paired(ctx, by_row[r.key], by_row["full"]) for r in others}
        figures[name] = {"label": labels.get(name, name), "rates": rates, "full_minus": diffs}
        paper = paper_rows.get(name)
        table.append(
            [
                labels.get(name, name),
                *(fmt_rate(rates[r.key]) for r in rows),
                *(fmt_diff(diffs[r.key]) for r in others),
                " / ".join(paper_col(experiment, paper, r.key) for r in rows) if paper else "",
            ]
        )
    return figures, table


def _average(row: str) -> str:
    """The paper's average of the full model against `row` over its perturbations."""
    return (
        f"{paper_col('robustness', 'average', 'full')} vs {paper_col('robustness', 'average', row)} (average), "
        f"{paper('robustness', 'average', 'full').table}"
    )


def _label(name: str, severity: float) -> str:
    """'texture (severity 3, revision 2)': a row names its definition's revision past the first."""
    from avavla.envs.perturbations import revision

    rev = revision(name)
    return f"{name} (severity {severity:g}" + (f", revision {rev})" if rev > 1 else ")")


def robustness(ctx) -> Result:
    """BC, w/o RL and the full model under the 7 perturbations at the scale's severities, and clean."""
    rows = [ROWS["bc"], ROWS["no_rl"], ROWS["full"]]
    conditions = {"clean": ()} | {name: ((name, sev),) for name, sev in ctx.scale.severities.items()}
    cells = _conditions(ctx, rows, conditions)
    labels = {name: _label(name, sev) for name, sev in ctx.scale.severities.items()}
    labels["all shifted"] = "all perturbations (pooled)"
    paper_rows = {name: name for name in ctx.scale.severities} | {"all shifted": "average"}
    figures, table = _shift_table(ctx, rows, cells, labels, "robustness", paper_rows)
    physical = [n for n in ("object_mass", "joint_friction") if n in cells]
    claims = [
        claim("full above BC under perturbation (pooled)", _average("bc"), figures["all shifted"]["full_minus"]["bc"]),
        claim(
            "full above w/o RL under perturbation (pooled)",
            _average("no_rl"),
            figures["all shifted"]["full_minus"]["no_rl"],
        ),
    ]
    if physical:
        phys = {r.key: [c for n in physical for c in cells[n][r.key]] for r in rows}
        figures["physical"] = paired(ctx, phys["no_rl"], phys["full"])
        gains = " / ".join(
            f"{paper('robustness', n, 'full').value - paper('robustness', n, 'no_rl').value:+.1f}"
            for n in ("object_mass", "joint_friction")
        )
        claims.append(
            claim(
                "RL denoising helps under dynamics shifts (object mass, joint friction)",
                f"{gains} points over w/o RL, tab:robustness",
                figures["physical"],
            )
        )
    head = [
        "condition",
        *(r.label for r in rows),
        "full - BC (paired)",
        "full - w/o RL (paired)",
        "paper OFT / w/o RL / full",
    ]
    notes = [
        "severities are on envs/perturbations.py's 0..5 scale (0 = off); each perturbation draws its change "
        "per episode from (perturbation seed, episode seed), so every row sees the same shifted episodes",
        "BC is the OpenVLA-OFT column's analogue (same encoder and head, no latent reasoning)",
    ]
    plots = [
        success_bars(
            ctx,
            "robustness",
            "success under perturbations",
            list(cells),
            {r.label: [figures[c]["rates"][r.key] for c in cells] for r in rows},
        )
    ]
    return finish(figures, markdown(head, table), claims, notes, plots, "robustness")


def transfer(ctx) -> Result:
    """A proxy for cross-embodiment transfer: BC and the full model under action gain, rotation and rate changes."""
    rows = [ROWS["bc"], ROWS["full"]]
    conditions = {"clean": ()} | {name: ((name, sev),) for name, sev in ctx.scale.proxies.items()}
    cells = _conditions(ctx, rows, conditions)
    labels = {name: _label(name, sev) for name, sev in ctx.scale.proxies.items()}
    labels["all shifted"] = "all proxies (pooled)"
    figures, table = _shift_table(ctx, rows, cells, labels, "transfer", {})
    gain = {m: paper("transfer", "full", m).value - paper("transfer", "bc", m).value for m in ("spatial", "object")}
    table[-1][-1] = f"Ours - OpenVLA-OFT: {gain['spatial']:+.1f} (Spatial), {gain['object']:+.1f} (Object)"
    claims = [
        claim(
            "the full model transfers better than BC (proxy, pooled)",
            vs("transfer", "full", "bc", "spatial"),
            figures["all shifted"]["full_minus"]["bc"],
        )
    ]
    head = ["condition (embodiment proxy)", *(r.label for r in rows), "full - BC (paired)", "paper (tab:transfer)"]
    notes = [
        PROXY_NOTE,
        "paper: zero-shot Franka -> xArm7 on LIBERO Spatial / Object SR: "
        + ", ".join(
            f"{paper('transfer', k, 'spatial').row} {paper_col('transfer', k, 'spatial')} / "
            f"{paper_col('transfer', k, 'object')}"
            for k in ("bc", "pi0", "full")
        ),
    ]
    plots = [
        success_bars(
            ctx,
            "transfer",
            "embodiment proxies (not a second robot)",
            list(cells),
            {r.label: [figures[c]["rates"][r.key] for c in cells] for r in rows},
        )
    ]
    return finish(figures, markdown(head, table), claims, notes, plots, "transfer")
