"""Experiment plots that must stay readable at MT50's size."""

import struct
from types import SimpleNamespace

import pytest

from avavla.envs.suites import ALL_TASKS, MT10, task_group
from avavla.experiments.success import _per_task_plot

pytest.importorskip("matplotlib")


def _png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def _cells(tasks, n_seeds):
    return [{"per_task": {t: float(i % 11) * 10 for i, t in enumerate(tasks)}} for _ in range(n_seeds)]


@pytest.mark.parametrize("tasks, n_seeds", [(MT10, 3), (ALL_TASKS, 1)])
def test_per_task_plot_stays_a_readable_size(tmp_path, tasks, n_seeds):
    """MT50 x 3 rows drawn side by side would be ~100 inches wide; it lies one task per row instead."""
    ctx = SimpleNamespace(plots=tmp_path / "plots", folder=tmp_path, scale=SimpleNamespace(eval_episodes=10))
    ctx.plots.mkdir()
    cells = {row: _cells(tasks, n_seeds) for row in ("BC", "w/o RL", "full")}
    rel = _per_task_plot(ctx, "suite", cells)
    width, height = _png_size(tmp_path / rel)
    assert width <= 2200 and height <= 2200, (width, height)
    assert len(tasks) == 50 or width > height  # MT10 side by side, MT50 one task per row


def test_mt50_rows_are_ordered_by_difficulty_group(tmp_path, monkeypatch):
    import matplotlib.axes

    seen = {}
    original = matplotlib.axes.Axes.set_yticks

    def spy(self, ticks, labels=None, **kw):
        if labels is not None:
            seen["labels"] = list(labels)
        return original(self, ticks, labels, **kw)

    monkeypatch.setattr(matplotlib.axes.Axes, "set_yticks", spy)
    ctx = SimpleNamespace(plots=tmp_path, folder=tmp_path, scale=SimpleNamespace(eval_episodes=10))
    _per_task_plot(ctx, "mt50", {"full": _cells(ALL_TASKS, 1)})
    groups = [label.rsplit("(", 1)[1].rstrip(")") for label in seen["labels"]]
    order = ["easy", "medium", "hard", "very hard"]
    assert len(groups) == 50 and groups == sorted(groups, key=order.index)
    assert groups.count("easy") == sum(task_group(t) == "easy" for t in ALL_TASKS)
