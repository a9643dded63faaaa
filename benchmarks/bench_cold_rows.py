"""The exact stage reading memory-mapped rows that are not in the page cache: with and without read-ahead advice.

Loads ``--objects`` bank files memory-mapped (as ``posebank serve`` does), then, ``--queries`` times per mode, drops
their pages from the page cache (``MADV_DONTNEED`` on the maps, then ``POSIX_FADV_DONTNEED`` on the files: no
root needed) and times ``BankIndex.exact_scores`` on ``--templates`` random templates of every object, which is
what a query routed to that many objects reads (the probe). Modes alternate, so the machine's drift hits both:

- ``advised``: every row range advised to the kernel first (``BankIndex.read_ahead``, the engine's choice where
  the mapped rows outgrow half the memory: ``POSEBANK_BANK_READ_AHEAD``);
- ``unadvised``: the rows faulted in one after the other (the engine's choice where they fit).

    .venv/bin/python benchmarks/bench_cold_rows.py --banks /tmp/posebank-many-objects/copy-*.npz --objects 64

Bank files on a tmpfs cannot be dropped from memory; the script says so and stops.
"""

from __future__ import annotations

import argparse
import mmap
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from service.engine.match import matching  # noqa: E402
from service.engine.match.bank import load_bank  # noqa: E402
from service.engine.match.mapped import mapping_of  # noqa: E402


def drop_from_cache(paths: list[Path], masked: list[matching.MaskedDescriptors]) -> None:
    """Drop the bank files' pages from this process's maps, then from the page cache."""
    for rows in masked:
        mapping = mapping_of(rows.codes)
        if mapping is not None:
            mapping[0].madvise(mmap.MADV_DONTNEED)
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--banks", type=Path, nargs="+", required=True, help="bank files (format 2 or 3)")
    parser.add_argument("--objects", type=int, default=64, help="banks read by each query")
    parser.add_argument("--templates", type=int, default=16, help="random templates read per bank and query")
    parser.add_argument("--queries", type=int, default=8, help="cold queries per mode")
    parser.add_argument("--threshold", type=float, default=0.2)
    args = parser.parse_args()
    paths = sorted(args.banks)[:args.objects]
    index = matching.BankIndex.build([(f"{k:05d}", path.stem, load_bank(path, mmap=True).prepared)
                                      for k, path in enumerate(paths)])
    if any(mapping_of(rows.codes) is None for rows in index.masked):
        raise SystemExit("a bank's rows could not be mapped (format 1, or a compressed member)")
    rng = np.random.default_rng(0)
    query = rng.standard_normal(index.dense_shape).astype(np.float32)
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    print(f"{len(paths)} banks ({sum(p.stat().st_size for p in paths) / 1e9:.1f} GB), {args.templates} random "
          f"templates each per query, {args.queries} cold queries per mode")
    times: dict[str, list[float]] = {"advised": [], "unadvised": []}
    for _ in range(args.queries):
        for mode in times:
            index.read_ahead = mode == "advised"
            rows = np.concatenate([entry.start + rng.choice(entry.count, args.templates, replace=False)
                                   for entry in index.objects])
            drop_from_cache(paths, index.masked)
            started = time.perf_counter()
            index.exact_scores(query, rows, args.threshold)
            times[mode].append((time.perf_counter() - started) * 1e3)
            started = time.perf_counter()
            index.exact_scores(query, rows, args.threshold)
            if (time.perf_counter() - started) * 1e3 > 0.5 * times[mode][-1]:
                raise SystemExit("the rows read as fast cold as cached: the files could not be dropped from the "
                                 "page cache (a tmpfs?)")
    for mode, values in times.items():
        print(f"{mode:>9}: cold read + score p50 {statistics.median(values):.1f} ms, min {min(values):.1f}, "
              f"max {max(values):.1f} ({len(values)} queries)")


if __name__ == "__main__":
    main()
