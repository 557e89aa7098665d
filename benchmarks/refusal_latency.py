"""Seconds from the command to the one-line refusal of a misspelt key, against what the same
refusal costs once the recipe's modules are imported (the import alone), in one process.

    python benchmarks/refusal_latency.py --repeats 3

Each row runs a fresh interpreter: ``recipes/<recipe>.py n_agent=64`` (refused by
:func:`compass_rl.cli.preflight` before torch loads) and ``python -c "import <the recipe's
modules>"``. The last line is ``refusal_speedup_vs_import=<ratio>`` (fly.py).
"""

import argparse
import platform
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: recipe -> (a misspelt override, the modules the recipe imports before hydra composes)
CASES = {
    "fly": ("n_agent=64", "compass_rl.policies, compass_rl.evaluation.flight, compass_rl.evaluation.plots"),
    "dagger_bc": ("train.epoch=3", "compass_rl.training.parts, compass_rl.evaluation.evaluate"),
    "live": ("n_agent=64", "compass_rl.policies, compass_rl.live.server"),
}


def wall(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(args, cwd=ROOT, capture_output=True, check=False)
    return time.perf_counter() - t0


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per cell (the best kept)")
    args = parser.parse_args()
    print(f"{cpu_name()}, {date.today()}; best of {args.repeats}")
    print("| recipe | refusal s | import s | import / refusal |")
    print("| --- | --- | --- | --- |")
    ratios = {}
    for recipe, (typo, modules) in CASES.items():
        refusal = min(wall([sys.executable, f"recipes/{recipe}.py", typo])
                      for _ in range(args.repeats))
        imports = min(wall([sys.executable, "-c", f"import {modules}"])
                      for _ in range(args.repeats))
        ratios[recipe] = imports / refusal
        print(f"| {recipe}.py | {refusal:.2f} | {imports:.2f} | {ratios[recipe]:.1f}× |")
    print(f"refusal_speedup_vs_import={ratios['fly']:.1f}")


if __name__ == "__main__":
    main()
