"""Compare bench_streams results side by side: exact-match delivery per row,
the sum over the rows every file has, and wrong-valid, for two or more
``bench_streams.py --json`` files (receivers, seeds or code versions).

    python benchmarks/compare_streams.py before.json after.json [--labels before,after]

A row is shown when any file has it; a file without it shows "-" and is left
out of nothing but that row (the sum is over the rows every file has).
Exit 2 for a missing or malformed file.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence


def load(path: str) -> dict[str, dict]:
    """condition name -> its result row, from one bench_streams --json file."""
    data = json.loads(Path(path).read_text())
    rows = data["conditions"]
    return {r["condition"]: r for r in rows}


def table(runs: Sequence[dict[str, dict]], labels: Sequence[str]) -> str:
    names: list[str] = []
    for run in runs:
        names += [n for n in run if n not in names]
    common = [n for n in names if all(n in run for run in runs)]
    rows: list[list[str]] = [["row", *labels]]
    for n in names:
        rows.append([n, *("-" if n not in run else f"{run[n]['em']}/{run[n]['n']}" for run in runs)])
    rows.append([f"sum ({len(common)} rows)",
                 *(f"{sum(run[n]['em'] for n in common)}/{sum(run[n]['n'] for n in common)}" for run in runs)])
    rows.append(["wrong valid", *(str(sum(r["wrong_valid"] for r in run.values())) for run in runs)])
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return "\n".join(r[0].ljust(widths[0]) + "".join(c.rjust(w + 2) for c, w in zip(r[1:], widths[1:]))
                     for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="compare_streams", description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", metavar="FILE", help="bench_streams.py --json results")
    ap.add_argument("--labels", help="comma-separated column names (default: the file names)")
    a = ap.parse_args(argv)
    labels = a.labels.split(",") if a.labels else [Path(f).stem for f in a.files]
    if len(labels) != len(a.files):
        ap.error(f"{len(labels)} labels for {len(a.files)} files")
    try:
        runs = [load(f) for f in a.files]
    except (OSError, ValueError, KeyError, TypeError) as e:
        ap.error(f"cannot read a bench_streams result: {e}")
    print(table(runs, labels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
