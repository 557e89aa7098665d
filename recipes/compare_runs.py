"""Side-by-side table of training runs evaluated on the same test flights.

    python recipes/compare_runs.py compass_rl/weights/compass outputs/train/compass/release
    python recipes/compare_runs.py outputs/train/compass/oracle outputs/train/compass/reader \
        outputs/train/compass/language outputs/train/compass/loop --out outputs/train/stages.json

(the stages side by side need a curriculum whose every stage flew its test flights:
``python recipes/dagger_bc.py eval.final_duration=30``; a run that flew none has a row with
0 flights and no figures.)

Reads each run's ``metrics.json`` (written by ``recipes/dagger_bc.py``; a release folder
holds its last stage's; every run of one
config flies the same test prompts from the same initial conditions), prints a markdown
table against the project's targets with 95 % intervals of the median heading error and of the
misread share, then per class and per template (with their intervals), then each run
against the one before it flight by flight (:func:`compass_rl.evaluation.confidence.paired_comparison`),
and writes the rows as one JSON file.
"""

import argparse
import json
import sys
from pathlib import Path

from compass_rl.evaluation.confidence import flight_intervals, moving_errors, paired_comparison
from compass_rl.evaluation.evaluate import MISREAD_DEG, TEMPLATE_GROUPS
from compass_rl.io import write_json_atomic

#: (metric, heading, format, target text, pass test)
COLUMNS = (
    ("heading_error_deg", "median heading error", "{:.2f}°", "≤ 2°", lambda v: v <= 2),
    ("misread_rate", "moving flights > 10° off", "{:.0%}", "≤ 5 %", lambda v: v <= 0.05),
    ("one_fragment_rate", "one fragment", "{:.0%}", "≥ 95 %", lambda v: v >= 0.95),
    ("largest_fragment_share", "largest group (median)", "{:.0%}", "", None),
    ("mean_speed", "median speed", "{:.2f} m/s", "5 ± 0.25 m/s", lambda v: abs(v - 5) <= 0.25),
    ("stop_max_speed", '"stop": fastest flight', "{:.3f} m/s", "< 0.1 m/s", lambda v: v < 0.1),
    ("flights", "flights", "{}", "", None),
    ("wall_s", "wall time", "{:.0f} s", "", None),
    ("peak_rss_gb", "peak RSS", "{:.1f} GB", "≤ 8 GB", lambda v: v <= 8),
)
#: the per-class and per-template tables
GROUP_COLUMNS = ("heading_error_deg", "misread_rate", "one_fragment_rate", "stop_max_speed",
                 "flights")
#: the 95 % interval printed after a metric, where the row has one
INTERVALS = {"heading_error_deg": "heading_error_ci95", "misread_rate": "misread_ci95"}


def _cells(row: dict, columns) -> list[str]:
    cells = []
    for key, _, fmt, _, ok in columns:
        v = row.get(key)
        ci = row.get(INTERVALS.get(key))
        cells.append("–" if v is None else fmt.format(v)
                     + (f" ({fmt.format(ci[0])} to {fmt.format(ci[1])})" if ci else "")
                     + ("" if ok is None or ok(v) else " ✗"))
    return cells


#: how a group of the per-class and per-template tables picks its flights
GROUPS = {"by_class": lambda m, name: m.get("klass") == name,
          "by_template": lambda m, name: m.get("heldout_template") == TEMPLATE_GROUPS.get(name)}


def run_labels(runs: list[str]) -> dict[str, str]:
    """Each run folder's label in the tables: its name, with as many parent folders as it
    takes to tell runs of the same name apart (``demo-a/loop``, ``demo-b/loop``)."""
    parts = {run: Path(run).parts for run in runs}
    depth = {run: 1 for run in runs}
    while True:
        labels = {run: "/".join(parts[run][-depth[run]:]) for run in runs}
        clash = [run for run in runs if list(labels.values()).count(labels[run]) > 1
                 and depth[run] < len(parts[run])]
        if not clash:
            return labels
        for run in clash:
            depth[run] += 1


def with_intervals(row: dict, per_flight: list[dict]) -> None:
    """Add the 95 % intervals of the run's moving flights to ``row``, and of each group's
    flights to its per-class and per-template summaries."""
    row.update(flight_intervals(moving_errors(per_flight), MISREAD_DEG))
    for group, member in GROUPS.items():
        for name, sub in row.get(group, {}).items():
            sub.update(flight_intervals(
                moving_errors([m for m in per_flight if member(m, name)]), MISREAD_DEG))


def paired_table(runs: list[dict], label: dict[str, str]) -> tuple[list[str], list[dict]]:
    """Each run against the one before it on the same moving test flights."""
    lines = ["| run | against | moving flights | misread by both | by the run only | by the other "
             "only | McNemar p | median error difference | Wilcoxon p |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    rows = []
    for before, run in zip(runs, runs[1:]):
        names = f"| {label[run['run']]} | {label[before['run']]} |"
        try:
            c = paired_comparison(run["per_flight"], before["per_flight"], MISREAD_DEG)
        except ValueError as e:
            lines.append(f"{names} {e} |" + " |" * 6)
            continue
        rows.append({"run": run["run"], "against": before["run"], **c})
        lines.append(f"{names} {c['flights']} | {c['misread_both']} | {c['misread_only_a']} | "
                     f"{c['misread_only_b']} | {c['mcnemar_p']:.2g} | "
                     f"{c['median_error_difference_deg']:+.2f}° | {c['wilcoxon_p']:.2g} |")
    return lines, rows


def group_table(rows: list[dict], group: str, label: dict[str, str]) -> list[str]:
    """One line per run and group (``by_class`` or ``by_template``) of the summaries."""
    columns = [c for c in COLUMNS if c[0] in GROUP_COLUMNS]
    lines = [f"| run | {group[3:]} | " + " | ".join(c[1] for c in columns) + " |",
             "| --- | --- | " + " | ".join("---" for _ in columns) + " |"]
    for row in rows:
        for name, sub in row.get(group, {}).items():
            lines.append(f"| {label[row['run']]} | {name} | "
                         + " | ".join(_cells(sub, columns)) + " |")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders holding metrics.json")
    parser.add_argument("--out", type=Path, default=None, help="write the rows here (JSON)")
    args = parser.parse_args(argv)
    rows, flown = [], []
    for run in args.runs:
        path = run / "metrics.json"
        if not path.is_file():
            raise SystemExit(f"{path} is missing: train that run first (recipes/dagger_bc.py)")
        metrics = json.loads(path.read_text())
        per_flight = metrics.get("per_flight")
        rows.append({"run": str(run), **metrics["summary"]})
        if per_flight:
            with_intervals(rows[-1], per_flight)
            flown.append({"run": str(run), "per_flight": per_flight})
    label = run_labels([row["run"] for row in rows])
    lines = ["| run | stage | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "| --- | --- | " + " | ".join("---" for _ in COLUMNS) + " |"]
    for row in rows:
        lines.append(f"| {label[row['run']]} | {row['stage']} | "
                     + " | ".join(_cells(row, COLUMNS)) + " |")
    lines.append("| target | | " + " | ".join(c[3] for c in COLUMNS) + " |")
    for group in ("by_class", "by_template"):
        if any(group in row for row in rows):
            lines += ["", *group_table(rows, group, label)]
    paired = []
    if len(flown) > 1:
        paired_lines, paired = paired_table(flown, label)
        lines += ["", *paired_lines]
    print("\n".join(lines))
    if args.out is not None:
        write_json_atomic(args.out, {"runs": rows, "paired": paired, "table": lines})
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
