"""Per-episode stats aggregate exactly to the stats of all frames; stats.json round trip."""

from __future__ import annotations

import numpy as np
import pytest

from avavla.data import DemoDataset, load_stats
from avavla.data.stats import aggregate_stats, array_stats


def test_aggregate_equals_direct():
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(n, 3)) * (i + 1) + i for i, n in enumerate((5, 17, 1, 40))]
    agg = aggregate_stats([array_stats(p) for p in parts])
    direct = array_stats(np.concatenate(parts))
    for name in ("mean", "std", "min", "max", "count"):
        np.testing.assert_allclose(agg[name], direct[name], rtol=1e-12, atol=1e-12)


def test_dataset_stats_match_frames(synthetic_root):
    stats = load_stats(synthetic_root)
    arrays = DemoDataset(synthetic_root).arrays
    for key in ("observation.state", "action", "label.progress", "label.full_state", "frame_index"):
        x = arrays[key].reshape(len(arrays[key]), -1).astype(np.float64)
        np.testing.assert_allclose(stats[key]["mean"].reshape(-1), x.mean(0), rtol=1e-5, atol=1e-6, err_msg=key)
        np.testing.assert_allclose(stats[key]["std"].reshape(-1), x.std(0), rtol=1e-4, atol=1e-6, err_msg=key)
        np.testing.assert_allclose(stats[key]["min"].reshape(-1), x.min(0), rtol=1e-6, err_msg=key)
        np.testing.assert_allclose(stats[key]["max"].reshape(-1), x.max(0), rtol=1e-6, err_msg=key)
        assert stats[key]["count"][0] == len(x)


def test_image_stats_per_channel_in_unit_range(synthetic_root):
    img = load_stats(synthetic_root)["observation.images.corner2"]
    pixels = DemoDataset(synthetic_root).arrays["observation.images.corner2"].reshape(-1, 3) / 255.0
    assert img["mean"].shape == (3, 1, 1)
    np.testing.assert_allclose(img["mean"].reshape(-1), pixels.mean(0), rtol=1e-5)
    np.testing.assert_allclose(img["std"].reshape(-1), pixels.std(0), rtol=1e-4)


def test_missing_stats_file(synthetic_root, tmp_path):
    with pytest.raises(ValueError, match="stats.json"):
        load_stats(tmp_path)
