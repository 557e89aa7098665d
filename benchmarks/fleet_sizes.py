"""The compiled latent step over changing fleet sizes: automatic dynamic shapes against
static ones.

    python benchmarks/fleet_sizes.py                     # gemma3-270m, N = 256 .. 2048
    python benchmarks/fleet_sizes.py --engine tiny --sizes 256 320 384 448

A run that flies many fleet sizes (``recipes/evaluate.py experiment=all``, DAgger rounds of
different sizes) steps the LM at each of them. Its compiled RMSNorms and MLPs
(``engine.kernels``, :mod:`compass_rl.language.lm_kernels`) either compile once per step shape
with static sizes (``dynamic=False``), so that after dynamo's recompile limit (8 graphs per
block) every new shape runs eager, or compile static for the first shape and once more with
the changed sizes symbolic (``dynamic=None``, the library's setting). Each mode steps a fleet
of each ``--sizes`` in turn, on ``--programs`` shared programs (the engine's wrapped
prompts of real commands), from a fresh dynamo cache and no inductor graph cache: the first step (compilation
included) and the best of ``--repeats`` more. Baseline: the eager step. All of it runs once
per ``--dtypes`` entry (``engine.dtype``; ``int8``, the default's last, quantises the LM's
linear layers), in one process; beside each size: the dynamic steady step's achieved
fraction of this CPU's matmul rate in that dtype at the step's own linear-layer shapes
(``precision.matmul_seconds``; int8: int8 by int8 into int32 without the activations'
quantisation) and its z's cosine and largest error against the first dtype's. Last lines:
the whole sequence's wall time per dtype and mode,
``fleet_sizes_<dtype>_matmul_fraction=<f>`` (summed over the sizes),
``fleet_sizes_<dtype>_speedup_vs_<first>=<x>`` (dynamic steady steps) and, in the first
dtype, ``fleet_sizes_dynamic_speedup_vs_eager=<x>`` and
``fleet_sizes_dynamic_speedup_vs_static=<x>`` (the steady steps summed over the sizes).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import torch
import torch._dynamo
import torch._inductor.config
from torch._dynamo.utils import counters

from compass_rl.language.engines import engine_config, make_engine
from compass_rl.language import lm_kernels
from compass_rl.modules.reasoner import LMReasoner
from compass_rl.precision import (LM_BENCHMARK_DTYPES_HELP, agreement, benchmark_dtypes,
                                   cpu_flags, keep_freed_memory, linear_shapes, matmul_seconds,
                                   skipped_dtypes_note)

COMMANDS = ("go east", "head north", "stop", "fly heading 294.5", "toward three o'clock",
            "the opposite of South", "to the left side of the map", "SE")
MODES = ("eager", "static", "dynamic")  # dynamic: the library's own lm_kernels._compiled


def run_mode(reasoner: LMReasoner, mode: str, sizes: list[int], repeats: int) -> dict:
    """``{size: (first step s, best steady step s)}``, each size's last z, the graphs
    compiled and the wall time."""
    torch._dynamo.reset()
    lm_kernels._compiled.cache_clear()
    saved = lm_kernels._compiled
    if mode == "static":
        lm_kernels._compiled = functools.cache(functools.partial(torch.compile, dynamic=False))
    reasoner.engine.compiled_kernels = mode != "eager"
    graphs, t0, out, z = counters["stats"]["unique_graphs"], time.perf_counter(), {}, {}
    try:
        with torch.no_grad():
            for n in sizes:
                f = torch.randn(n, reasoner.embedding_dim,
                                generator=torch.Generator().manual_seed(n)) * 0.1
                index = torch.arange(n) % reasoner.num_programs
                times = []
                for _ in range(repeats + 1):
                    t = time.perf_counter()
                    z[n] = reasoner.step(f, index)
                    times.append(time.perf_counter() - t)
                out[n] = (times[0], min(times[1:]))
    finally:
        lm_kernels._compiled = saved
    return {"steps": out, "z": z, "graphs": counters["stats"]["unique_graphs"] - graphs,
            "wall": time.perf_counter() - t0}


def run_dtype(args, dtype: str) -> dict:
    """Every mode over the sizes with the LM in ``dtype``, and the seconds this CPU takes
    for each size's step's linear-layer matmuls."""
    engine = make_engine(dataclasses.replace(engine_config(args.engine), kernels="compiled",
                                             dtype=dtype), gradients=False)
    reasoner = LMReasoner(engine=engine)
    reasoner.set_programs([engine.prompt_ids(c) for c in COMMANDS[: args.programs]])
    results = {mode: run_mode(reasoner, mode, args.sizes, args.repeats) for mode in MODES}
    layers = engine.decoder().layers[: engine.ell]
    results["matmul"] = {n: matmul_seconds(linear_shapes(layers, n * reasoner.loop_tokens),
                                           engine.precision) for n in args.sizes}
    results["ell"] = engine.ell
    return results


def print_table(args, dtypes: list[str], runs: dict) -> dict[str, float]:
    """The table, a row per dtype and size; returns each dtype's matmul fraction (the
    dynamic steady steps' matmuls over their time, summed over the sizes)."""
    print("| dtype | robots | eager step | static: first / steady | dynamic: first / steady "
          "| steady, static / dynamic | dynamic steady: matmul fraction "
          f"| z vs {dtypes[0]}: cosine (min) / largest error |")
    print("|---|---|---|---|---|---|---|---|")
    fraction, ref = {}, runs[dtypes[0]]["dynamic"]["z"]
    for d in dtypes:
        results = runs[d]
        for n in args.sizes:
            (_, e), (sf, ss), (df, ds) = (results[m]["steps"][n] for m in MODES)
            print(f"| {d} | {n} | {e:.3f} s | {sf:.2f} / {ss:.3f} s | {df:.2f} / {ds:.3f} s "
                  f"| {ss / ds:.2f} | {results['matmul'][n] / ds:.0%} "
                  f"| {agreement(results['dynamic']['z'][n], ref[n])} |")
        fraction[d] = (sum(results["matmul"].values())
                       / sum(s for _, s in results["dynamic"]["steps"].values()))
    return fraction


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="gemma3-270m")
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[256, 384, 512, 768, 1024, 1536, 2048])
    parser.add_argument("--programs", type=int, default=8, help="shared programs (<= 8)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--dtypes", default=benchmark_dtypes(int8=True),
                        help=LM_BENCHMARK_DTYPES_HELP)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if not 1 <= args.programs <= len(COMMANDS) or args.repeats < 1:
        raise SystemExit(f"--programs must lie in [1, {len(COMMANDS)}] and --repeats be >= 1")
    if min(args.sizes) * 2 < lm_kernels.MIN_ROWS:
        raise SystemExit(f"--sizes must be >= {lm_kernels.MIN_ROWS // 2} robots: smaller "
                         "steps run eager in every mode")
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()
    torch._inductor.config.fx_graph_cache = False  # every mode compiles from cold
    dtypes = args.dtypes.split(",")
    runs = {d: run_dtype(args, d) for d in dtypes}
    print(f"engine {args.engine} (ell = {runs[dtypes[0]]['ell']}), {args.programs} shared "
          f"programs, {torch.get_num_threads()} threads, CPU {cpu_flags()}; baselines: eager, "
          f"{dtypes[0]} (across dtypes){skipped_dtypes_note(dtypes)}")
    fraction = print_table(args, dtypes, runs)
    steady = {d: {m: sum(s for _, s in runs[d][m]["steps"].values()) for m in MODES}
              for d in dtypes}
    for d in dtypes:
        for mode in MODES:
            print(f"{d} {mode}: {runs[d][mode]['graphs']} graphs compiled, the whole sequence "
                  f"{runs[d][mode]['wall']:.1f} s")
    for d in dtypes:
        print(f"fleet_sizes_{d}_matmul_fraction={fraction[d]:.3g}")
    for d in dtypes[1:]:
        print(f"fleet_sizes_{d}_speedup_vs_{dtypes[0]}="
              f"{steady[dtypes[0]]['dynamic'] / steady[d]['dynamic']:.2f}")
    base = steady[dtypes[0]]
    print(f"fleet_sizes_dynamic_speedup_vs_eager={base['eager'] / base['dynamic']:.2f}")
    print(f"fleet_sizes_dynamic_speedup_vs_static={base['static'] / base['dynamic']:.2f}")


if __name__ == "__main__":
    main()
