"""Keep freed memory in the process instead of handing it back to the OS (glibc only).

glibc's ``malloc`` serves every block above its mmap threshold (at most 32 MiB) with a fresh
``mmap`` and returns it with ``munmap`` when freed. The feature maps of these networks are tens
to hundreds of MiB each (a 64-channel 320x320 float32 map at batch 4 is 105 MiB), so each
forward and backward pass maps, zero-fills and unmaps gigabytes: on a 2-core CPU that page-fault
work was a third of an ``act()`` at batch 1 and more than half at batch 4, and it made larger
batches slower per sample (``bench/README.md`` has the figures).

:func:`retain_freed_memory` tells glibc to serve large blocks from its heap and to trim the heap
only when more than 2 GiB at its top are free, so freed blocks are reused. The resident set
stays near its peak instead of shrinking between passes. The ``cliport`` command calls it (set ``CLIPORT_RETAIN_FREED_MEMORY=0`` to opt out);
library users may call it themselves. It changes no numbers, only where memory comes from.

:func:`return_freed_memory` does the opposite, for the least resident memory: it fixes the mmap
threshold at glibc's initial 128 KiB (by default glibc raises it up to 32 MiB as large blocks are
freed, and then keeps freed blocks below it on the heap), so every large block goes back to the
OS when freed. ``cliport train --low-memory`` calls it; it is the same as starting the process with
``MALLOC_MMAP_THRESHOLD_=131072``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["retain_freed_memory", "return_freed_memory", "ENV_OPT_OUT"]

#: Set to ``0`` to keep glibc's default behaviour in the ``cliport`` command.
ENV_OPT_OUT = "CLIPORT_RETAIN_FREED_MEMORY"

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
_DEFAULT_MMAP_THRESHOLD = 128 * 1024  # glibc's initial mmap and trim thresholds
_DEFAULT_MMAP_MAX = 65536
_TRIM_THRESHOLD = 2**31 - 1  # the largest value mallopt takes: trim only above 2 GiB free at the top
#: glibc reads these at start-up, so child processes (spawned workers) behave the same.
_CHILD_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(_TRIM_THRESHOLD)}


def _mallopt():
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt


def retain_freed_memory(*, children: bool = True) -> bool:
    """Serve large allocations from the heap and keep freed memory for reuse.

    Returns True when glibc accepted the settings, False where there is no glibc (other
    platforms, musl) and nothing was changed. With ``children`` the same settings are put in
    ``os.environ`` so processes started from here (data and evaluation workers) inherit them.
    """
    mallopt = _mallopt()
    if mallopt is None:
        return False
    ok = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    if ok and children:
        for key, value in _CHILD_ENV.items():
            os.environ.setdefault(key, value)
    return ok


def return_freed_memory(*, children: bool = True) -> bool:
    """Hand every large freed block back to the OS at once: the least resident memory, at the
    cost of mapping and zero-filling large blocks again on each pass.

    Undoes :func:`retain_freed_memory` when it was called before. Returns True when glibc accepted
    the settings, False where there is no glibc. With ``children`` processes started from here
    inherit them (``MALLOC_MMAP_THRESHOLD_``; the variables of :func:`retain_freed_memory` are
    removed from ``os.environ``).
    """
    mallopt = _mallopt()
    if mallopt is None:
        return False
    ok = (bool(mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)) and bool(mallopt(_M_MMAP_THRESHOLD, _DEFAULT_MMAP_THRESHOLD))
          and bool(mallopt(_M_TRIM_THRESHOLD, _DEFAULT_MMAP_THRESHOLD)))
    if ok and children:
        for key in _CHILD_ENV:
            os.environ.pop(key, None)
        os.environ["MALLOC_MMAP_THRESHOLD_"] = str(_DEFAULT_MMAP_THRESHOLD)
    return ok
