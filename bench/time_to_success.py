"""Table of where each run's time went, from the CSVs and times.txt that a GPU script left in a
folder: process wall clock, compile, set-up (the rest of the time before the first epoch), demos,
learning, the wall clock and episodes at which the training success rate (sampled policy, last
1,000 episodes) first reached 95%, its final value, and the greedy evaluation at the end of the
run.

    python bench/time_to_success.py DIR
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

TARGET = 0.95


def main(folder: Path) -> None:
    times = {}
    if (folder / "times.txt").exists():
        times = dict(line.split() for line in (folder / "times.txt").read_text().splitlines())
    print(
        f"{'run':<12} {'process s':>9} {'compile s':>9} {'hits':>5} {'set-up s':>8} {'demos s':>7} "
        f"{'learning s':>10} {'to 95% s':>8} {'episodes':>8} {'final':>6} {'greedy':>6}"
    )
    for name in sorted(set(times) | {p.stem for p in folder.glob("*.csv")}):
        path = folder / f"{name}.csv"
        rows = list(csv.DictReader(path.open())) if path.exists() else []
        # The epochs' rows; the greedy evaluations at the end of the run (and of each part of a
        # resumed one) are rows of their own: the last is the final policy's.
        greedy = next((r for r in reversed(rows) if r.get("eval/success_rate")), {})
        rows = [r for r in rows if r.get("episode/success_rate")]
        hit = next((r for r in rows if float(r["episode/success_rate"]) >= TARGET), None)
        last = rows[-1] if rows else {}

        def cell(row, key, fmt="{:.0f}"):
            return fmt.format(float(row[key])) if row and row.get(key) else "-"

        print(
            f"{name:<12} {float(times.get(name, 'nan')):>9.0f} {cell(last, 'perf/compile_s'):>9} "
            f"{cell(last, 'perf/compile_cache_hits'):>5} {cell(last, 'perf/setup_s'):>8} "
            f"{cell(last, 'perf/demos_s'):>7} "
            f"{cell(last, 'perf/learning_s'):>10} {cell(hit, 'perf/wall_clock_s'):>8} "
            f"{cell(hit, 'episodes'):>8} {cell(last, 'episode/success_rate', '{:.1%}'):>6} "
            f"{cell(greedy, 'eval/success_rate', '{:.1%}'):>6}"
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
