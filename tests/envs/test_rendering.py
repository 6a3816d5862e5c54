import imageio.v3 as iio
import numpy as np
import pytest

from avavla.envs import EnvConfig, MetaWorldEnv

pytestmark = pytest.mark.sim


def test_rendered_png_is_not_blank(tmp_path):
    env = MetaWorldEnv(EnvConfig(task="pick-place", image_size=96))
    obs, _ = env.reset(seed=0)
    path = tmp_path / "corner2.png"
    iio.imwrite(path, obs["observation.images.corner2"])
    img = iio.imread(path)
    assert img.shape == (96, 96, 3)
    assert img.std() > 20, "image looks uniform"
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 100
    assert 20 < img.mean() < 235, "image looks black or white"


def test_closing_one_renderer_keeps_another_intact():
    # mujoco.Renderer.close frees GL buffers in whichever context is current (see CameraRenderer.close).
    doomed = MetaWorldEnv(EnvConfig(task="reach", image_size=32))
    keep = MetaWorldEnv(EnvConfig(task="reach", image_size=32))  # made current last
    before = keep.reset(seed=0)[0]["observation.images.corner2"]
    doomed.close()
    after = keep.reset(seed=0)[0]["observation.images.corner2"]
    np.testing.assert_array_equal(before, after)
