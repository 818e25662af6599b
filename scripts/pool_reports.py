#!/usr/bin/env python3
"""Pools the paired comparisons of several `g2a report` JSON files over G, OTG and MTG.

`g2a report` pools the runs of one recipe within one pipeline. Runs of the same pipeline
file under other training seeds (`set = ["train.seed=N"]` on every train stage, each its own
pipeline) are separate reports; this adds their discordant pairs over the unseen levels
(each report's `unseen` cell: G, OTG and MTG together) comparison by comparison and gives
McNemar's exact two-sided p on the sums.

    scripts/pool_reports.py out/run/report-seed0.json out/run/report-seed1001.json ...
"""

import json
import sys
from math import comb


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p for b and c discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def main(paths: list[str]) -> None:
    if not paths:
        sys.exit("usage: pool_reports.py REPORT.json [REPORT.json ...]")
    pooled: dict[tuple[str, str], list[tuple[int, int, int]]] = {}
    for path in paths:
        with open(path) as f:
            report = json.load(f)
        for row in report["paired"]:
            key = (row["first"]["name"], row["second"]["name"])
            u = row["unseen"]
            pooled.setdefault(key, []).append((u["first_only"], u["second_only"], u["pairs"]))
    print(f"G+OTG+MTG over {len(paths)} reports: first only : second only, per report and pooled")
    print("| first | second | per report | pooled | pairs | difference | exact McNemar p |")
    print("|---|---|---|---|---|---|---|")
    for (first, second), cells in pooled.items():
        if len(cells) != len(paths):
            print(f"({first} against {second} is in {len(cells)} of {len(paths)} reports; left out)")
            continue
        b = sum(c[0] for c in cells)
        c = sum(c[1] for c in cells)
        n = sum(c[2] for c in cells)
        each = ", ".join(f"{x}:{y}" for x, y, _ in cells)
        diff = 100.0 * (b - c) / n if n else 0.0
        print(f"| {first} | {second} | {each} | {b}:{c} | {n} | {diff:+.1f} | {mcnemar_exact(b, c):.2g} |")


if __name__ == "__main__":
    main(sys.argv[1:])
