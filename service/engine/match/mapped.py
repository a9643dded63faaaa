"""Arrays memory-mapped from a region of a file, and read-ahead advice for the parts of them about to be read.

A bank's masked rows are served from a copy-on-write map of the bank file (``bank.load_bank(..., mmap=True)``), so
the process holds only the pre-stages and the page cache holds the rows queries read. When the banks outgrow the
page cache, a query's exact stage finds most of its rows on disk. Touched one after the other, each missing page
is a synchronous read, with the kernel's read-around (128 kB by default) for each: thousands of serial reads a
query at 1,000 objects. ``will_need`` tells the kernel every row range the stage is about to read first
(``madvise(MADV_WILLNEED)``), so the reads are queued together and overlap (benchmarks/bench_cold_rows.py).
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np


def map_region(path: str | Path, start: int, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """The bytes of ``path`` from ``start`` as a C-ordered ``dtype`` array of ``shape``, mapped copy-on-write:
    writable to numpy (the compiled kernels take only writable arrays), never written back to the file."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape))
    aligned = start - start % mmap.ALLOCATIONGRANULARITY
    with open(path, "rb") as handle:
        mapping = mmap.mmap(handle.fileno(), start - aligned + count * dtype.itemsize, access=mmap.ACCESS_COPY,
                            offset=aligned)
    return np.frombuffer(mapping, dtype, count=count, offset=start - aligned).reshape(shape)


def mapping_of(array: np.ndarray) -> tuple[mmap.mmap, int] | None:
    """The map ``array`` is a view of (``map_region``) and the byte offset of its first element in it; None
    for an array in the process's own memory."""
    base: object = array
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):  # np.frombuffer's view of the map
        base = base.obj
    if not isinstance(base, mmap.mmap):
        return None
    return base, array.ctypes.data - np.frombuffer(base, np.uint8, count=1).ctypes.data


def will_need(mapping: tuple[mmap.mmap, int], starts: np.ndarray, stops: np.ndarray) -> None:
    """Advise the kernel that bytes [starts[i], stops[i]) of the mapped array (``mapping_of``) are read next,
    so that those not in the page cache are read ahead, together. Ranges are widened to whole pages; ranges
    that then touch are merged into one call."""
    region, offset = mapping
    page = mmap.PAGESIZE
    keep = stops > starts
    first = (np.asarray(starts[keep], np.int64) + offset) // page
    last = (np.asarray(stops[keep], np.int64) + offset - 1) // page
    if not len(first):
        return
    order = np.argsort(first, kind="stable")
    first, last = first[order], np.maximum.accumulate(last[order])
    # a new run starts where a range begins past the pages of every range before it
    run_starts = np.flatnonzero(np.concatenate([[True], first[1:] > last[:-1] + 1]))
    run_ends = np.append(run_starts[1:], len(first)) - 1
    for lo, hi in zip(first[run_starts], last[run_ends]):
        region.madvise(mmap.MADV_WILLNEED, int(lo) * page, int(hi - lo + 1) * page)


def will_need_segments(mapping: tuple[mmap.mmap, int], offsets: np.ndarray, segments: np.ndarray,
                       row_bytes: int) -> None:
    """``will_need`` for the rows of the chosen ``segments`` of a mapped (rows, ...) array whose segment n is rows
    [offsets[n], offsets[n + 1]) of ``row_bytes`` each (a template's masked rows, or its cells' points)."""
    chosen = np.asarray(segments, np.int64)
    will_need(mapping, offsets[chosen] * row_bytes, offsets[chosen + 1] * row_bytes)


def physical_memory_bytes(cgroup_limit: Path = Path("/sys/fs/cgroup/memory.max")) -> int:
    """The memory the page cache and this process share: the machine's, or the container's cgroup (v2) limit
    where that is lower (a Kubernetes pod's, for instance)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        limit = cgroup_limit.read_text().strip()
    except OSError:
        return total
    return min(total, int(limit)) if limit.isdigit() else total
