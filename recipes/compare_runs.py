"""Side-by-side table of training runs evaluated on the same test flights.

    python recipes/compare_runs.py outputs/demo/oracle outputs/demo/language outputs/demo/loop \
        --out outputs/demo/metrics.json

Reads each run's ``metrics.json`` (written by ``recipes/dagger_bc.py``; every run of one
config flies the same test prompts from the same initial conditions), prints a markdown
table against the issue's demo targets, and writes the rows as one JSON file.
"""

import argparse
import json
import sys
from pathlib import Path

from compass_rl.io import write_json_atomic

#: (metric, heading, format, target text, pass test)
COLUMNS = (
    ("heading_error_deg", "median heading error", "{:.2f}°", "≤ 5°", lambda v: v <= 5),
    ("one_fragment_rate", "one fragment", "{:.0%}", "≥ 90 %", lambda v: v >= 0.9),
    ("largest_fragment_share", "largest group (median)", "{:.0%}", "", None),
    ("mean_speed", "median speed", "{:.2f} m/s", "5 ± 0.5 m/s", lambda v: abs(v - 5) <= 0.5),
    ("stop_mean_speed", '"stop": speed', "{:.2f} m/s", "< 0.5 m/s", lambda v: v < 0.5),
    ("wall_s", "wall time", "{:.0f} s", "", None),
    ("peak_rss_gb", "peak RSS", "{:.1f} GB", "≤ 8 GB", lambda v: v <= 8),
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders holding metrics.json")
    parser.add_argument("--out", type=Path, default=None, help="write the rows here (JSON)")
    args = parser.parse_args(argv)
    rows = []
    for run in args.runs:
        path = run / "metrics.json"
        if not path.is_file():
            raise SystemExit(f"{path} is missing: train that run first (recipes/dagger_bc.py)")
        rows.append({"run": str(run), **json.loads(path.read_text())["summary"]})
    lines = ["| run | stage | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "| --- | --- | " + " | ".join("---" for _ in COLUMNS) + " |"]
    for row in rows:
        cells = []
        for key, _, fmt, _, ok in COLUMNS:
            v = row.get(key)
            cells.append("–" if v is None else fmt.format(v) + ("" if ok is None or ok(v) else " ✗"))
        lines.append(f"| {Path(row['run']).name} | {row['stage']} | " + " | ".join(cells) + " |")
    lines.append("| target | | " + " | ".join(c[3] for c in COLUMNS) + " |")
    print("\n".join(lines))
    if args.out is not None:
        write_json_atomic(args.out, {"runs": rows, "table": lines})
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
