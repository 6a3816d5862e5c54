"""torch's intra-op thread count for a block of code.

Small-batch inference and PPO minibatches are many tiny ops; on a 2-core machine whose cores
also render env frames, extra OpenMP threads only spin against the env workers. Measured here:
policy inference at batch 2 during evaluation took 556 ms per call with 2 threads and 16 ms with
1; one PPO update of 128 control steps took 10 s with 2 threads and 0.3 s with 1.
"""

from __future__ import annotations

import contextlib
import sys


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the block with torch.set_num_threads(n); None or 0 leaves the count unchanged."""
    torch = sys.modules.get("torch")
    if torch is None or not n:
        yield
        return
    saved = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(saved)
