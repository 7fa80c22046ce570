#!/usr/bin/env python3
"""The README's figures table, made from the benchmarks' JSON results.

Usage: ``python bench/report.py bench/results/*.json`` prints a Markdown table with one
row per target: benchmark, target name, measured value, the target, and whether it is met.
"""

from __future__ import annotations

import argparse
import json
import operator
import sys
from pathlib import Path

_OPS = {"<=": operator.le, ">=": operator.ge}


def rows(result: dict) -> list[str]:
    name = result["benchmark"]
    out = []
    for target, spec in sorted(result.get("targets", {}).items()):
        value, op, goal = spec["value"], spec["op"], spec["target"]
        met = "yes" if _OPS[op](value, goal) else "**no**"
        out.append(f"| {name} | {target} | {value:.4g} | {op} {goal:g} | {met} |")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", type=Path, help="bench JSON files")
    args = parser.parse_args(argv)
    print("| benchmark | target | measured | goal | met |")
    print("|---|---|---|---|---|")
    for path in args.results:
        try:
            result = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            print(f"cannot read {path}: {exc}", file=sys.stderr)
            return 1
        for row in rows(result):
            print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
