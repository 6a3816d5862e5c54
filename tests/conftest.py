"""Shared test setup. MuJoCo picks its GL backend at import, so choose it before any test imports it."""

from avavla.envs.gl import configure_gl_defaults

configure_gl_defaults()


import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture
def one_thread():
    """Tiny tensors: intra-op threads only contend on a shared 2-core machine (measured 14 s vs 0.4 s for
    300 gate steps on a busy box). Modules opt in with `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)
