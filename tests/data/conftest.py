"""Shared fixtures: small synthetic datasets in the collection schema (no simulator)."""

from __future__ import annotations

import pytest

from avavla.data.synthetic import make_synthetic_dataset


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    """3 tasks x 2 episodes of 12 or 20 frames, 16x16 images."""
    return make_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "ds")
