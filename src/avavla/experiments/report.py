"""`avavla report DIR`: one markdown report of every experiment run into DIR (`avavla experiment --out DIR`).

Writes DIR/report.md: for each experiment, in the paper's order, its table (ours beside the paper's
numbers), the claims checked, its plots (embedded by relative path, so the folder can be moved or
zipped as a whole) and the command that reproduces it; experiments not run yet are listed with theirs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from avavla.utils.io import atomic_write_text

REPORT_MD = "report.md"
PREAMBLE = (
    "Meta-World analogues of the tables of the paper *Think Less, Act Early: Reinforced Latent Reasoning with "
    "Early Exit in Vision-Language-Action Models*, produced by "
    "`avavla experiment`. The paper's column holds its LIBERO / CALVIN numbers (an OpenVLA-OFT backbone on "
    "an A100); ours are Meta-World runs of this package on the machine below, so compare directions and "
    "ratios, not levels. Success figures are pooled over seeds with their 95% Wilson interval and episode "
    "count; differences between rows are paired over the same episodes (95% bootstrap interval)."
)


def load_results(folder: Path) -> dict[str, dict]:
    from avavla.experiments import EXPERIMENTS

    found = {}
    for name in EXPERIMENTS:
        path = folder / name / "results.json"
        if path.is_file():
            found[name] = json.loads(path.read_text())
    return found


def section(name: str, res: dict, folder: Path) -> str:
    table = (folder / name / "table.md").read_text().strip() if (folder / name / "table.md").is_file() else ""
    lines = [
        f'<a id="{name}"></a>',
        "",
        f"## {name}: {res['title']}",
        "",
        f"Paper: `{res['paper_table']}`. Scale `{res['scale']}` ({res['suite']}, {res['eval_episodes_per_task']} "
        f"episodes per task and seed, up to {res['eval_max_steps']} steps), seeds {res['seeds']}"
        + "".join(f" ({suite}: {seeds})" for suite, seeds in res.get("suite_seeds", {}).items())
        + ", "
        f"this run {res['seconds']:.0f} s, {res['cells_computed']} of its {res.get('cells', '?')} cells computed "
        f"(the rest from the cache; the cells took {res.get('cell_seconds', 0):.0f} s to measure, "
        f"training aside).",
        "",
        f"```bash\n{res['command']}\n```",
        "",
        table,
        "",
    ]
    lines += [f"![{Path(p).stem}]({name}/{p})" for p in res.get("plots", [])]
    return "\n".join(lines)


def build_report(folder: str | Path) -> Path:
    from avavla.experiments import EXPERIMENTS

    folder = Path(folder)
    found = load_results(folder)
    if not found:
        raise ValueError(f"{folder}: no <experiment>/results.json; run `avavla experiment NAME --out {folder}` first")
    first = next(iter(found.values()))
    m = first["machine"]
    head = [
        "# AVA-VLA on Meta-World: the paper's tables",
        "",
        PREAMBLE,
        "",
        f"Commit {first['git_commit']}; {m['platform']}, {m['cpus']} CPUs, torch {m['torch']}"
        + (f", {m['cuda']}" if m.get("cuda") else "")
        + f"; load average at the start {m['load_average']}.",
        "",
    ]
    head += [f"- [{n}](#{n}): {EXPERIMENTS[n].title} (`{EXPERIMENTS[n].paper_table}`)" for n in found]
    missing = [n for n in EXPERIMENTS if n not in found]
    if missing:
        head += [
            "",
            "Not run yet: "
            + ", ".join(f"`avavla experiment {n} --scale {first['scale']} --out {folder}`" for n in missing),
        ]
    text = "\n".join(head) + "\n\n" + "\n\n".join(section(n, r, folder) for n, r in found.items()) + "\n"
    path = folder / REPORT_MD
    atomic_write_text(path, text)
    return path


def cli_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="avavla report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("folder", help="the --out folder of `avavla experiment`")
    args = p.parse_args(argv)
    try:
        path = build_report(args.folder)
    except ValueError as exc:
        print(f"avavla report: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
