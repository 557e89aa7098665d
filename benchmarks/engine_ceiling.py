"""The engine's own ceiling on the zero-shot test commands: asked directly, no training.

    python benchmarks/engine_ceiling.py                         # gemma3-270m and smollm2
    python benchmarks/engine_ceiling.py --engines qwen3-1.7b --shots 5 --numeric 128

For each engine (hub engines only when already cached) and each test set of
:mod:`compass_rl.evaluation.engine_ceiling` (one prompt per concept phrasing, one per
secondary-intercardinal phrasing, ``--numeric`` bearings in digits; test split, never
trained on) the rose word the engine scores most likely, zero-shot and ``--shots``-shot,
and for Numeric the bearing it writes after ``--shots`` examples. Cells: prompts answered
within half a rose sector ("exact") and the median heading error; the concept row also
gives the cardinal concepts alone. The released policy's flown figures on the same classes
are docs/results.md's ``experiment=generalization`` and ``experiment=rose16``. The last lines are
``engine_ceiling_<engine>_<set>_<mode>_median_deg=<deg>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from compass_rl.evaluation.engine_ceiling import engine_ceiling
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.precision import cpu_flags


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engines", nargs="+", default=["gemma3-270m", "smollm2"])
    parser.add_argument("--dtype", default="float32", help="the engines' dtype")
    parser.add_argument("--shots", type=int, default=5)
    parser.add_argument("--numeric", type=int, default=64, help="Numeric test prompts")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.shots < 1 or args.numeric < 1:
        raise SystemExit("--shots and --numeric must be >= 1")
    corpus = build_corpus(0)
    print(f"{args.dtype}, {torch.get_num_threads()} threads, CPU {cpu_flags()}; seed "
          f"{args.seed}", flush=True)
    print("| engine | test set | asked | prompts | exact | median error | cardinal concepts exact |")
    print("|---|---|---|---|---|---|---|", flush=True)
    results, skipped = {}, []
    for name in args.engines:
        config = dataclasses.replace(engine_config(name), dtype=args.dtype)
        if config.kind == "pretrained":  # never download here: use what is cached
            config = dataclasses.replace(config, local_files_only=True)
        try:
            engine = make_engine(config)
        except (OSError, ValueError) as err:
            skipped.append(f"{name} ({str(err).splitlines()[0][:100]})")
            continue
        t0 = time.perf_counter()
        results[name] = rows = engine_ceiling(engine, corpus, shots=args.shots,
                                              numeric=args.numeric, seed=args.seed)
        del engine
        for r in rows:
            cardinal = f"{r['cardinal_exact']:.0%}" if "cardinal_exact" in r else "-"
            print(f"| {name} | {r['set']} | {r['mode']} | {r['prompts']} | {r['exact']:.0%} | "
                  f"{r['median_error_deg']:.1f}° | {cardinal} |")
        print(f"| {name}: {time.perf_counter() - t0:.0f} s | | | | | | |", flush=True)
    if skipped:
        print(f"not run: {'; '.join(skipped)}")
    for name, rows in results.items():
        for r in rows:
            mode = r["mode"].replace(", ", "_").replace(" ", "_").replace("-", "")
            print(f"engine_ceiling_{name}_{r['set']}_{mode}_median_deg={r['median_error_deg']:.3g}")


if __name__ == "__main__":
    main()
