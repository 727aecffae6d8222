"""Thread settings for the small matrix products of an episode and of an archive search.

torch splits even tiny products over its intra-op threads; on a busy machine those threads
only wait on each other, so a per-step forward pass (thesis §5.2.2) or a k-nearest search
(eqs. 5–6) runs on one thread instead.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["one_torch_thread"]


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run the block on one intra-op torch thread, then restore the process's setting.

    An episode's matrix products are small: split over threads they only wait on each
    other, and on a busy machine a step can then take milliseconds instead of microseconds.
    """
    threads = torch.get_num_threads()
    if threads > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if threads > 1:
            torch.set_num_threads(threads)
