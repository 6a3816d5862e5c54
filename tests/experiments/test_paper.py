"""Every number of experiments/paper.py is in the paper's .tex, in the table and row it names."""

import re
from pathlib import Path

import pytest

from avavla.experiments.paper import PAPER

ROOT = Path(__file__).resolve().parents[2]
TEX = next(
    (
        p
        for p in (
            ROOT.parent / "shared" / "paper" / "ava_vla.tex",
            ROOT / "shared" / "paper" / "ava_vla.tex",
            ROOT / "paper" / "ava_vla.tex",
        )
        if p.is_file()
    ),
    None,
)


def normalise(text: str) -> str:
    text = re.sub(r"\\cite\{[^}]*\}", "", text)
    text = re.sub(r"\\textbf\{([^}]*)\}", r"\1", text)
    return text.replace("$", "").replace("\\%", "").replace(",", "").replace("{", "").replace("}", "").strip()


def table_lines(tex: str, label: str) -> list[str]:
    at = tex.index(f"\\label{{{label}}}")
    start, end = tex.rindex("\\begin{table", 0, at), tex.index("\\end{table", at)
    return tex[start:end].splitlines()


def row_numbers(lines: list[str], row: str) -> list[float]:
    """The numbers of the first line whose first cell is `row` (or starts with it)."""
    cells = [(normalise(line.split("&")[0]), line) for line in lines if "&" in line]
    want = normalise(row)
    line = next((ln for first, ln in cells if first == want), None) or next(
        (ln for first, ln in cells if first.startswith(want)), None
    )
    assert line is not None, f"no row {row!r}"
    rest = normalise(line.split("&", 1)[1])
    return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", rest)]


@pytest.mark.skipif(TEX is None, reason="needs the paper's LaTeX source, ava_vla.tex, in this checkout's paper/")
def test_every_paper_number_is_in_its_table():
    tex = TEX.read_text()
    checked = 0
    for experiment, rows in PAPER.items():
        for ours, metrics in rows.items():
            for metric, v in metrics.items():
                numbers = row_numbers(table_lines(tex, v.table), v.row)
                assert any(abs(n - v.value) < 1e-9 for n in numbers), (experiment, ours, metric, v, numbers)
                checked += 1
    assert checked > 80
