"""A trained checkpoint flown in float32 and in bfloat16 on its own test flights.

    python benchmarks/precision_flights.py outputs/demo/language/checkpoints/last.pt

The checkpoint's final-evaluation flights (its test prompts, N, duration, seeds) fly twice in
one process: with the LM and the learned modules in float32 (the baseline) and in bfloat16
(``engine.dtype`` and ``compute_dtype``). Per flight: the settled heading in each, their
difference, and the fragments. The table ends with the worst heading difference, the
number of flights whose fragments differ, and the wall time of each. The last lines are
``precision_max_heading_diff_deg=<d>``, ``precision_fragments_differ=<n>`` and
``precision_bf16_speedup_vs_fp32=<x>``.
"""

from __future__ import annotations

import argparse
import time

import torch

from compass_rl.config import command_for
from compass_rl.evaluation.metrics import heading_error_deg
from compass_rl.precision import EMULATED_BF16_SLOWDOWN, cpu_flags, keep_freed_memory, native_bf16
from compass_rl.evaluation.evaluate import evaluate, held_out_flights
from compass_rl.checkpoint import load_checkpoint
from compass_rl.policies import load_trained_policy


def fly_in(path: str, dtype: str, *, limit: int | None) -> tuple[list[dict], float]:
    """The checkpoint's test flights with everything in ``dtype``; per-flight metrics and
    the wall time of the flights."""
    cfg = load_checkpoint(path)["config"]
    prompts, env_config = held_out_flights(cfg)
    prompts = prompts[:limit] if limit else prompts
    policy = load_trained_policy(path, commands=[command_for(p).commands[0] for p in prompts],
                                 engine_dtype=dtype, compute_dtype=dtype)
    t0 = time.perf_counter()
    result = evaluate(policy, prompts, env_config=env_config,
                      duration=cfg["eval"]["final_duration"],
                      settle_window=cfg["eval"]["settle_window"])
    return result["per_flight"], time.perf_counter() - t0


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--limit", type=int, default=None, help="fly only the first flights")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--emulated", action="store_true",
                        help="fly bfloat16 even where this CPU emulates it")
    args = parser.parse_args(argv)
    if not (native_bf16("cpu") or args.emulated):
        raise SystemExit(f"this CPU ({cpu_flags()}) emulates bfloat16, about "
                         f"{EMULATED_BF16_SLOWDOWN}x slower than float32: run the benchmark on a "
                         "CPU with AMX or AVX512-BF16, or pass --emulated to fly anyway")
    keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    base, t_base = fly_in(args.checkpoint, "float32", limit=args.limit)
    low, t_low = fly_in(args.checkpoint, "bfloat16", limit=args.limit)
    print(f"{args.checkpoint}: {len(base)} test flights, {torch.get_num_threads()} threads, "
          f"CPU {cpu_flags()}; baseline: the same flights in float32")
    print("| flight | heading fp32 | heading bf16 | difference | fragments fp32 / bf16 |")
    print("|---|---|---|---|---|")
    worst, differ = 0.0, 0
    for a, b in zip(base, low):
        moving = a["target_speed"] > 0
        diff = (float(heading_error_deg(b["com_heading_deg"], a["com_heading_deg"])) if moving
                else 0.0)
        worst = max(worst, diff)
        differ += int(a["fragments"] != b["fragments"])
        shown = (f"{a['com_heading_deg']:.2f}° | {b['com_heading_deg']:.2f}° | {diff:.2f}°"
                 if moving
                 else f"stop {a['mean_speed']:.3f} m/s | stop {b['mean_speed']:.3f} m/s | -")
        print(f"| {a['prompt'][:40]} | {shown} | {a['fragments']} / {b['fragments']} |")
    print(f"| worst heading difference | | | {worst:.2f}° | {differ} of {len(base)} differ |")
    print(f"| wall time of the flights | {t_base:.1f} s | {t_low:.1f} s | "
          f"{t_base / t_low:.2f}× faster | |")
    print(f"precision_max_heading_diff_deg={worst:.2f}")
    print(f"precision_fragments_differ={differ}")
    print(f"precision_bf16_speedup_vs_fp32={t_base / t_low:.2f}")


if __name__ == "__main__":
    main()
