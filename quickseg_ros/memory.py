"""Process memory: give freed heap memory back to the operating system. Plain Python.

glibc keeps memory that was freed in its heaps for reuse, and raises its mmap threshold
each time a large block is freed, so after a model is swapped out the old model's
hundred-odd MB stay in the process's RSS for good. A long-running server that swaps models
every checkpoint calls ``return_freed_memory()`` once the old model is gone.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
        return None
    if trim is not None:
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def return_freed_memory() -> bool:
    """malloc_trim(0): every heap's free pages back to the OS. False where the C library has
    no malloc_trim."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
