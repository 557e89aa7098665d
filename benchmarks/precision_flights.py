"""A trained checkpoint flown in float32, bfloat16 and int8 on its own test flights.

    python benchmarks/precision_flights.py outputs/demo/language/checkpoints/last.pt
    python benchmarks/precision_flights.py <checkpoint> --dtypes float32,int8

The checkpoint's final-evaluation flights (its test prompts, N, duration, seeds) fly once per
``--dtypes`` entry in one process: float32 (the baseline), bfloat16 (``engine.dtype`` and
``compute_dtype``) and int8 (``engine.dtype=int8``: the LM's linear layers int8, the learned
modules float32). Per flight: the settled heading in each, their difference from the
baseline's, and the fragments. The table ends with the worst heading difference, the number
of flights whose fragments differ, the median heading error and the misread flights (more
than ``MISREAD_DEG`` off) of each with how many flights are misread in only one of a dtype
and the baseline, the wall time of each, and the latent updates' achieved
fraction of this CPU's matmul rate in that dtype at their own linear-layer shapes (each
step's rows as it ran, ``precision.matmul_seconds`` in the same process; int8: int8 by int8
into int32 without the activations' quantisation). Last lines:
``precision_<dtype>_latent_matmul_fraction=<f>``, then per dtype after the first
``precision_<dtype>_max_heading_diff_deg=<d>``, ``precision_<dtype>_fragments_differ=<n>``,
``precision_<dtype>_median_heading_error_diff_deg=<d>``,
``precision_<dtype>_misread_set_differs=<n>`` and ``precision_<dtype>_speedup_vs_fp32=<x>``,
bfloat16's last and named without the dtype: ``precision_max_heading_diff_deg=<d>``,
``precision_fragments_differ=<n>``, ``precision_median_heading_error_diff_deg=<d>``,
``precision_misread_set_differs=<n>`` and ``precision_bf16_speedup_vs_fp32=<x>``.
"""

from __future__ import annotations

import argparse
import time

import torch

from compass_rl.config import command_for
from compass_rl.evaluation.metrics import heading_error_deg
from compass_rl.precision import (EMULATED_BF16_SLOWDOWN, INT8, cpu_flags, keep_freed_memory,
                                   linear_shapes, matmul_seconds, native_bf16, timed,
                                   without_lm_gradients)
from compass_rl.evaluation.evaluate import MISREAD_DEG, evaluate, held_out_flights
from compass_rl.checkpoint import load_checkpoint
from compass_rl.policies import load_trained_policy

#: The names of the dtypes' last lines.
SHORT = {"bfloat16": "bf16", "float32": "fp32"}


def latent_shapes(reasoner, calls: dict) -> list[tuple[int, int, int]]:
    """The linear-layer shapes of every latent step ``calls`` recorded (argument shapes of
    ``step`` and ``step_at_rest``; the robots' index is the second argument)."""
    layers = reasoner.engine.decoder().layers[: reasoner.engine.ell]
    tokens = {"step": reasoner.loop_tokens, "step_at_rest": reasoner.loop_tokens - 1}
    return [shape for name, shapes in calls.items() for args in shapes
            for shape in linear_shapes(layers, args[1].numel() * tokens[name])]


def fly_in(path: str, dtype: str, *, limit: int | None) -> tuple[list[dict], float, float]:
    """The checkpoint's test flights with the LM in ``dtype`` (the learned modules too, but
    float32 for int8); per-flight metrics, the wall time of the flights, and the latent
    updates' achieved fraction of this CPU's matmul rate (NaN without an LM)."""
    cfg = load_checkpoint(path)["config"]
    prompts, env_config = held_out_flights(cfg)
    prompts = prompts[:limit] if limit else prompts
    with without_lm_gradients():
        policy = load_trained_policy(path, commands=[command_for(p).commands[0] for p in prompts],
                                     engine_dtype=dtype,
                                     compute_dtype="float32" if dtype == INT8 else dtype)
    reasoner, totals = getattr(policy, "reasoner", None), {}
    calls: dict[str, list] = {"step": [], "step_at_rest": []}
    if reasoner is not None:
        for name, shapes in calls.items():
            setattr(reasoner, name, timed(getattr(reasoner, name), totals, "latent",
                                          shapes=shapes))
    t0 = time.perf_counter()
    result = evaluate(policy, prompts, env_config=env_config,
                      duration=cfg["eval"]["final_duration"],
                      settle_window=cfg["eval"]["settle_window"])
    seconds = time.perf_counter() - t0
    fraction = (matmul_seconds(latent_shapes(reasoner, calls), reasoner.engine.precision)
                / totals["latent"] if totals.get("latent") else float("nan"))
    return result["per_flight"], seconds, fraction


def heading_diff(a: dict, b: dict) -> float:
    """The settled heading's difference between two flights of one prompt (0 for a stop)."""
    if a["target_speed"] <= 0:
        return 0.0
    return float(heading_error_deg(b["com_heading_deg"], a["com_heading_deg"]))


def misread(flights: list[dict]) -> set[str]:
    """The prompts of the moving flights settled more than ``MISREAD_DEG`` off their command."""
    return {f["prompt"] for f in flights
            if f["target_speed"] > 0 and f["heading_error_deg"] > MISREAD_DEG}


def median_error(flights: list[dict]) -> float:
    """The median settled heading error of the moving flights [deg]."""
    return float(torch.tensor([f["heading_error_deg"] for f in flights
                               if f["target_speed"] > 0]).median())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--dtypes", default="float32,bfloat16,int8",
                        help="comma-separated engine.dtype values, the first is the baseline")
    parser.add_argument("--limit", type=int, default=None, help="fly only the first flights")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--emulated", action="store_true",
                        help="fly bfloat16 even where this CPU emulates it")
    args = parser.parse_args(argv)
    dtypes = args.dtypes.split(",")
    if "bfloat16" in dtypes and not (native_bf16("cpu") or args.emulated):
        raise SystemExit(f"this CPU ({cpu_flags()}) emulates bfloat16, about "
                         f"{EMULATED_BF16_SLOWDOWN}x slower than float32: run the benchmark on a "
                         "CPU with AMX or AVX512-BF16, pass --dtypes float32,int8, or pass "
                         "--emulated to fly anyway")
    keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    runs = {d: fly_in(args.checkpoint, d, limit=args.limit) for d in dtypes}
    base, others = runs[dtypes[0]][0], dtypes[1:]
    print(f"{args.checkpoint}: {len(base)} test flights, {torch.get_num_threads()} threads, "
          f"CPU {cpu_flags()}; baseline: the same flights in {dtypes[0]}")

    def row(label: str, headings: list[str], differences: list[str], fragments: str) -> None:
        print("| " + " | ".join([label, *headings, *differences, fragments]) + " |")

    row("flight", [f"heading {d}" for d in dtypes], [f"{d} difference" for d in others],
        "fragments " + " / ".join(dtypes))
    print("|---|" + "---|" * (2 * len(dtypes)))
    worst, differ = dict.fromkeys(others, 0.0), dict.fromkeys(others, 0)
    for i, a in enumerate(base):
        flights = [runs[d][0][i] for d in dtypes]
        diffs = {d: heading_diff(a, runs[d][0][i]) for d in others}
        for d in others:
            worst[d] = max(worst[d], diffs[d])
            differ[d] += int(a["fragments"] != runs[d][0][i]["fragments"])
        moving = a["target_speed"] > 0
        row(a["prompt"][:40],
            [f"{b['com_heading_deg']:.2f}°" if moving else f"stop {b['mean_speed']:.3f} m/s"
             for b in flights],
            [f"{diffs[d]:.2f}°" if moving else "-" for d in others],
            " / ".join(str(b["fragments"]) for b in flights))
    row("worst heading difference; flights whose fragments differ", [""] * len(dtypes),
        [f"{worst[d]:.2f}°; {differ[d]} of {len(base)}" for d in others], "")
    median = {d: median_error(runs[d][0]) for d in dtypes}
    misreads = {d: misread(runs[d][0]) for d in dtypes}
    row(f"median heading error; misread flights (> {MISREAD_DEG:.0f}°)",
        [f"{median[d]:.3f}°; {len(misreads[d])}" for d in dtypes],
        [f"{median[d] - median[dtypes[0]]:+.3f}°; {len(misreads[d] ^ misreads[dtypes[0]])} "
         "flights in one set only" for d in others], "")
    t_base = runs[dtypes[0]][1]
    row("wall time of the flights", [f"{runs[d][1]:.1f} s ({t_base / runs[d][1]:.2f}×)"
                                     for d in dtypes], [""] * len(others), "")
    row("latent updates: achieved fraction of this CPU's matmul rate at their shapes",
        [f"{runs[d][2]:.0%}" for d in dtypes], [""] * len(others), "")
    for d in dtypes:
        print(f"precision_{d}_latent_matmul_fraction={runs[d][2]:.3g}")
    for d in sorted(others, key=lambda d: d == "bfloat16"):  # bfloat16's lines last
        tag = "precision_" if d == "bfloat16" else f"precision_{d}_"
        print(f"{tag}max_heading_diff_deg={worst[d]:.2f}")
        print(f"{tag}fragments_differ={differ[d]}")
        print(f"{tag}median_heading_error_diff_deg={median[d] - median[dtypes[0]]:+.3f}")
        print(f"{tag}misread_set_differs={len(misreads[d] ^ misreads[dtypes[0]])}")
        print(f"precision_{SHORT.get(d, d)}_speedup_vs_{SHORT.get(dtypes[0], dtypes[0])}="
              f"{t_base / runs[d][1]:.2f}")


if __name__ == "__main__":
    main()
