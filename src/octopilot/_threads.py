"""One small thread pool for the kernels that release the GIL (ray casting, map updates):
made once, on first use, with as many workers as asked (at most the machine's cores, 4); and
the machine's physical memory, which builders of large maps check before they allocate."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

__all__ = ["pool", "workers", "physical_memory"]

_POOL: list[tuple[int, ThreadPoolExecutor]] = []


def workers(requested: int | None = None) -> int:
    """Threads to use: ``requested``, or the machine's cores, at most 4."""
    if requested is not None:
        return max(1, int(requested))
    return max(1, min(4, os.cpu_count() or 1))


def pool(n: int) -> ThreadPoolExecutor:
    """The pool of ``n`` workers (made again only when ``n`` changes)."""
    if not _POOL or _POOL[0][0] != n:
        _POOL[:] = [(n, ThreadPoolExecutor(max_workers=n, thread_name_prefix="octopilot"))]
    return _POOL[0][1]


def physical_memory() -> float:
    """Bytes of physical memory (8 GB assumed where the system does not say)."""
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not a POSIX system
        return 8e9
