"""Freed heap memory goes back to the OS (what the detection server does after each model swap)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from quickseg_ros.memory import return_freed_memory


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_freed_small_blocks_leave_the_rss_once_trimmed():
    # 100 kB blocks come from the heap, not from mmap: freeing them keeps them in the process
    blocks = [np.ones(100_000, np.uint8) for _ in range(3000)]
    held = rss_mb()
    keep = blocks[-1]  # a live block at the top of the heap stops the heap from simply shrinking
    del blocks
    after_free = rss_mb()
    assert return_freed_memory()
    trimmed = rss_mb()
    assert trimmed < after_free - 150, (held, after_free, trimmed)
    assert keep.sum() == 100_000
