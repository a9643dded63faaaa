"""Paired comparison of two `posebank eval` reports on the same queries (exact McNemar test).

Two models evaluated on the same 643 LM-O queries are not independent samples: what tells them apart is
the queries one gets right and the other wrong. This prints both Acc15s, those discordant counts, and the
two-sided exact McNemar p-value (binomial test on the discordant pairs). Usage:
    python -m model_export.paired_compare runs/A-bbox.json runs/B-bbox.json [--threshold 15]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def correct_by_query(report: dict, threshold_deg: float) -> dict[str, bool]:
    """Query key → right class and error below the threshold (the reports' Acc15 rule)."""
    return {q["key"]: q["pred_obj"] == q["obj_id"] and q["error_deg"] < threshold_deg for q in report["queries"]}


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: P(a split at least this uneven | each discordant pair is a fair coin)."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    parser.add_argument("--threshold", type=float, default=15.0)
    args = parser.parse_args()
    reports = [json.loads(path.read_text()) for path in (args.a, args.b)]
    if reports[0]["protocol"] != reports[1]["protocol"]:
        raise SystemExit(f"different protocols: {reports[0]['protocol']} vs {reports[1]['protocol']}")
    a, b = (correct_by_query(r, args.threshold) for r in reports)
    if a.keys() != b.keys():
        raise SystemExit(f"the reports cover different queries ({len(a)} vs {len(b)}, {len(a.keys() ^ b.keys())} differ)")
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    n = len(a)
    print(f"protocol {reports[0]['protocol']}, {n} queries, Acc{args.threshold:g}: "
          f"A {100 * sum(a.values()) / n:.1f} %, B {100 * sum(b.values()) / n:.1f} %")
    print(f"right only with A: {only_a}, only with B: {only_b}; B − A = {100 * (only_b - only_a) / n:+.1f} points; "
          f"exact McNemar p = {mcnemar_exact_p(only_a, only_b):.3f}")


if __name__ == "__main__":
    main()
