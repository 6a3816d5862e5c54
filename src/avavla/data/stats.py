"""Normalisation statistics: per-episode moments, their exact aggregation, and meta/stats.json I/O.

Each episode's stats are computed once where its raw frames are (the collection worker), kept in
meta/episodes as `stats/<key>/<stat>` like LeRobot does, and merged with the parallel-variance
formula, so the dataset's stats never need a second pass over the images.
Images follow LeRobot: per channel, on pixel values scaled to [0, 1], shape (3, 1, 1).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from avavla.data.layout import STATS_PATH, require_file

STAT_NAMES = ("mean", "std", "min", "max", "count")


def array_stats(values: np.ndarray, image: bool = False) -> dict[str, np.ndarray]:
    """mean/std/min/max/count over the first axis; images (T,H,W,3) uint8 reduce to (3,1,1) in [0,1]."""
    if image:
        x = values.reshape(-1, values.shape[-1]).astype(np.float64) / 255.0  # (T*H*W, 3)
        reshape = (values.shape[-1], 1, 1)
    else:
        x = values.reshape(len(values), -1).astype(np.float64)  # (T, D)
        reshape = values.shape[1:] or (1,)
    return {
        "mean": x.mean(0).reshape(reshape),
        "std": x.std(0).reshape(reshape),
        "min": x.min(0).reshape(reshape),
        "max": x.max(0).reshape(reshape),
        "count": np.array([len(values)]),
    }


def aggregate_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Exact stats of the union of several episodes from their own stats (weights = frame counts)."""
    counts = np.array([float(p["count"][0]) for p in parts])
    w = (counts / counts.sum()).reshape((-1,) + (1,) * parts[0]["mean"].ndim)
    means = np.stack([p["mean"] for p in parts])
    stds = np.stack([p["std"] for p in parts])
    mean = (w * means).sum(0)
    var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
    return {
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
        "min": np.stack([p["min"] for p in parts]).min(0),
        "max": np.stack([p["max"] for p in parts]).max(0),
        "count": np.array([int(counts.sum())]),
    }


def write_stats(root: Path, stats: dict[str, dict[str, np.ndarray]]) -> None:
    path = root / STATS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    as_lists = {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}
    path.write_text(json.dumps(as_lists, indent=2))


def load_stats(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """meta/stats.json as {feature key: {"mean", "std", "min", "max", "count", ...: np.ndarray}}."""
    path = require_file(Path(root) / STATS_PATH, "normalisation statistics")
    raw = json.loads(path.read_text())
    out = {}
    for key, st in raw.items():
        missing = [s for s in ("mean", "std", "min", "max") if s not in st]
        if missing:
            raise ValueError(f"{path}: field {key!r}: found stats {sorted(st)}, expected also {missing}")
        out[key] = {s: np.asarray(v, dtype=np.int64 if s == "count" else np.float32) for s, v in st.items()}
    return out
