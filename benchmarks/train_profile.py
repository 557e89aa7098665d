"""Where a finished training run's time went: per stage, each phase's wall and share.

    python benchmarks/train_profile.py outputs/train/compass          # a curriculum run
    python benchmarks/train_profile.py outputs/train/compass/oracle   # one stage

Reads the run folder only (nothing is run): each stage's ``phases_s`` (the recipe's
:class:`~compass_rl.training.profile.PhaseClock`: setup, warm start, collect, update,
validate, figures, test flights, other) from ``stages.json`` or ``metrics.json``. A stage
whose summary has no phases shows collect and update from its per-epoch scalars and the
rest unsplit. The table gives, per stage and phase, the wall seconds, the share of the
stage and of the run, and what the phase computes; the last lines are
``train_profile_<stage>_s=<s>`` and ``train_profile_total_s=<s>``.
"""

from __future__ import annotations

import argparse

from compass_rl.training.profile import DESCRIPTIONS, stage_profile


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a finished run's out_dir (curriculum or one stage)")
    args = parser.parse_args(argv)
    try:
        rows = stage_profile(args.run_dir)
    except FileNotFoundError as err:
        raise SystemExit(f"error: {err}") from None
    total = sum(r["wall_s"] for r in rows)
    print(f"# {args.run_dir}: {len(rows)} stage(s), {total:.0f} s")
    print("| stage | phase | wall [s] | share of stage | share of run | what it computes |")
    print("| --- | --- | ---: | ---: | ---: | --- |")
    for r in rows:
        for phase, seconds in r["phases"].items():
            if seconds < 0.05:
                continue
            print(f"| {r['stage']} | {phase} | {seconds:.0f} | {seconds / r['wall_s']:.0%} | "
                  f"{seconds / total:.0%} | {DESCRIPTIONS.get(phase, '')} |")
        print(f"| **{r['stage']}** | all | **{r['wall_s']:.0f}** | 100% | "
              f"{r['wall_s'] / total:.0%} | |")
    for r in rows:
        print(f"train_profile_{r['stage']}_s={r['wall_s']:.1f}")
    print(f"train_profile_total_s={total:.1f}")


if __name__ == "__main__":
    main()
