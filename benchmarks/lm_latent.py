"""Latent update with a cached prefix against a full forward of the whole program.

    python benchmarks/lm_latent.py                      # smollm2, N = 64, ~200-token prefixes
    python benchmarks/lm_latent.py --engine tiny --robots 8 --prefix 40
    python benchmarks/lm_latent.py --engine gemma3-270m --goal-tokens 3
    python benchmarks/lm_latent.py --engine gemma3-270m --deep-goal

Baseline: a full forward of every robot's program [P ‖ T ‖ f ‖ g] through the first ℓ
layers (what a reasoner without a prefix cache runs at every reasoning step). Measured: the
two-token step against the cached prefix (no gradient, as executed on a robot; forward +
backward as in training shown too), and the prefix cache's memory when every robot reads
its own program and when ``--shared`` programs are shared by the fleet (deduplicated)
against one cache row per robot. Prefixes are the engine's real wrapped prompt followed by
random trace tokens (timing does not depend on their content). With ``--shared`` programs
the step groups the robots of each program (their queries meet its stored keys in one
matmul); the row below it forces a per-robot gather of the stored keys, what a step costs
without grouping. Every measure runs once per ``--dtypes`` entry (``engine.dtype``), in
one process, one table. The last lines are
``latent_update_speedup_vs_full_forward=<ratio>`` (in the last dtype) and
``latent_update_bfloat16_speedup_vs_float32=<ratio>`` (the cached update, no grad).
With f held at rest (the language stage, the reader's pretraining) the step keeps f's keys
and values beside each program and runs g alone (``LMReasoner.step_at_rest``); its rows
time that against the two-token step on the same f, and the very last line is
``latent_update_at_rest_train_speedup_vs_two_token=<ratio>`` (forward + backward to g, in
the last dtype with a backward). ``int8`` (the default's last column) has none: its training
rows read n/a. Beside each dtype's no-grad update: z's cosine and largest error against the baseline
dtype, and the update's achieved fraction of this CPU's matmul rate in that dtype at the
step's own linear-layer shapes (measured in the same process, ``precision.matmul_seconds``;
int8: int8 by int8 into int32 without the activations' quantisation), also printed as
``latent_update_<dtype>_matmul_fraction=<f>``. ``--goal-tokens m`` (m > 1) also times the
update with m learned goal tokens (``model.goal.tokens``: m + 1 loop tokens) and ends with
``latent_update_goal_tokens_<m>_cost_vs_1=<ratio>`` (its time over the paper's two-token
update's, no grad, one program per robot, in the last dtype). ``--deep-goal`` times the
update with g's learned vector per layer (``model.goal.deep``) and ends with
``latent_update_deep_goal_cost_vs_paper=<ratio>`` (the same, its time over the paper's;
``..._train_cost_vs_paper``: forward + backward).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from compass_rl.language.engines import engine_config, make_engine
from compass_rl.language import prefix_attention
from compass_rl.modules.reasoner import LMReasoner, unique_programs
from compass_rl.precision import (INT8, LM_BENCHMARK_DTYPES_HELP, agreement, benchmark_dtypes,
                                   cpu_flags, keep_freed_memory, linear_shapes, matmul_seconds,
                                   skipped_dtypes_note)


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure(args, dtype: str) -> dict:
    """Timings and memory of the latent update with the LM in ``dtype``."""
    trains = dtype != INT8  # int8 has no backward: its training rows are n/a
    engine = make_engine(dataclasses.replace(engine_config(args.engine), ell=args.ell,
                                             dtype=dtype), gradients=trains)
    reasoner = LMReasoner(engine=engine)
    prompt = engine.prompt_ids("go east")
    if len(prompt) >= args.prefix:
        raise SystemExit(f"--prefix {args.prefix} is shorter than the wrapped prompt "
                         f"({len(prompt)} tokens): raise --prefix")
    gen = torch.Generator().manual_seed(0)
    vocab = engine.model.get_input_embeddings().weight.shape[0]

    def programs(n):
        return [prompt + torch.randint(vocab, (args.prefix - len(prompt),), generator=gen).tolist()
                for _ in range(n)]

    own = programs(args.robots)
    f = torch.randn(args.robots, engine.hidden_size, generator=gen) * 0.1
    index = torch.arange(args.robots)
    out = {"name": f"{engine.config.name}, ell={engine.ell}/{engine.num_layers}"}
    t0 = time.perf_counter()
    reasoner.set_programs(own)
    out["prefix"] = time.perf_counter() - t0
    out["own_bytes"] = reasoner.prefix.nbytes
    with torch.no_grad():
        out["full"] = _best_of(lambda: reasoner.full_forward(f, own), max(1, args.repeats - 1))
        out["step"] = _best_of(lambda: reasoner.step(f, index), args.repeats)
        out["z"] = reasoner.step(f, index)
        out["err"] = float((out["z"] - reasoner.full_forward(f, own)).abs().max())
        shared_index = torch.arange(args.robots) % args.shared
        reasoner.set_programs(own[: args.shared])
        out["shared_step"] = _best_of(lambda: reasoner.step(f, shared_index), args.repeats)
        limit, prefix_attention.MAX_PADDING = prefix_attention.MAX_PADDING, 0.0  # never group
        try:
            out["gathered_step"] = _best_of(lambda: reasoner.step(f, shared_index), args.repeats)
        finally:
            prefix_attention.MAX_PADDING = limit
        reasoner.set_programs(own)
    shapes = linear_shapes(engine.decoder().layers[: engine.ell],
                           args.robots * reasoner.loop_tokens)
    out["matmul"] = matmul_seconds(shapes, engine.precision, repeats=args.repeats)
    f_grad = f.clone().requires_grad_(trains)
    nan = float("nan")

    def train_step():
        reasoner.step(f_grad, index).square().mean().backward()

    out["train"] = _best_of(train_step, args.repeats) if trains else nan
    rest = f[0]
    with torch.no_grad():
        reasoner.cache.forget_rest()
        first = _best_of(lambda: reasoner.step_at_rest(rest, index), 1)  # keeps f's keys
        out["rest_step"] = _best_of(lambda: reasoner.step_at_rest(rest, index), args.repeats)
        out["rest_keep"] = max(first - out["rest_step"], 0.0)
        out["rest_err"] = float((reasoner.step_at_rest(rest, index)
                                 - reasoner.step(rest.expand_as(f), index)).abs().max())
    out["rest_train_pair"] = _best_of(
        lambda: reasoner.step(rest.expand_as(f), index).square().mean().backward(),
        args.repeats) if trains else nan
    out["rest_train"] = _best_of(
        lambda: reasoner.step_at_rest(rest, index).square().mean().backward(),
        args.repeats) if trains else nan
    shared, shared_rows = unique_programs([p for p in programs(args.shared)
                                           for _ in range(args.robots // args.shared)])
    out["dedup_bytes"] = reasoner.encode(shared).nbytes
    out["per_robot_bytes"] = out["dedup_bytes"] * len(shared_rows) // len(shared)
    if args.goal_tokens > 1:
        wide = LMReasoner(engine=engine, goal_tokens=args.goal_tokens)
        wide.set_programs(own)
        with torch.no_grad():
            out["goal_step"] = _best_of(lambda: wide.step(f, index), args.repeats)
        out["goal_train"] = _best_of(
            lambda: wide.step(f_grad, index).square().mean().backward(),
            args.repeats) if trains else nan
    if args.deep_goal:
        deep = LMReasoner(engine=engine, deep_goal=True)
        deep.set_programs(own)
        with torch.no_grad():
            deep.goal_layers.normal_().mul_(0.1)
            out["deep_step"] = _best_of(lambda: deep.step(f, index), args.repeats)
        out["deep_train"] = _best_of(
            lambda: deep.step(f_grad, index).square().mean().backward(),
            args.repeats) if trains else nan
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="smollm2")
    parser.add_argument("--ell", type=int, default=None, help="extraction depth; default L")
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--prefix", type=int, default=200, help="tokens of P ‖ T")
    parser.add_argument("--shared", type=int, default=8, help="distinct programs when shared")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dtypes", default=benchmark_dtypes(int8=True),
                        help=LM_BENCHMARK_DTYPES_HELP)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--goal-tokens", type=int, default=1,
                        help="also time the update with this many goal tokens (1: only the paper's)")
    parser.add_argument("--deep-goal", action="store_true",
                        help="also time the update with g's learned vector per layer")
    args = parser.parse_args(argv)
    if args.goal_tokens < 1:
        raise SystemExit(f"--goal-tokens {args.goal_tokens}: give 1 or more")
    keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    dtypes = args.dtypes.split(",")
    runs = {d: measure(args, d) for d in dtypes}
    base = runs[dtypes[0]]
    mib = 2 ** 20
    print(f"engine {base['name']}, {args.robots} robots, {args.prefix}-token prefixes, "
          f"{torch.get_num_threads()} threads, CPU {cpu_flags()}; baselines: the full forward "
          f"of the program (within a dtype), {dtypes[0]} (across dtypes)"
          f"{skipped_dtypes_note(dtypes)}")
    print("| measure | " + " | ".join(dtypes) + " | ratio |\n|---|" + "---|" * (len(dtypes) + 1))

    def row(label, key, fmt, unit, faster=True):
        cells = ["n/a" if runs[d][key] != runs[d][key] else fmt(runs[d][key]) + unit
                 for d in dtypes]
        ratio = base[key] / runs[dtypes[-1]][key] if runs[dtypes[-1]][key] else float("nan")
        word = "faster" if faster else "smaller"
        verdict = "-" if ratio != ratio else f"{ratio:.1f}× {word}"
        print(f"| {label} | " + " | ".join(cells) + f" | {verdict} |")

    ms = lambda t: f"{t * 1e3:.1f}"  # noqa: E731
    fraction = {d: runs[d]["matmul"] / runs[d]["step"] for d in dtypes}
    row("full forward [P‖T‖f‖g]", "full", ms, " ms")
    row("cached 2-token update, no grad, one program per robot", "step", ms, " ms")
    print("| the same: achieved fraction of this CPU's matmul rate at its linear shapes | "
          + " | ".join(f"{fraction[d]:.0%} ({runs[d]['matmul'] * 1e3:.1f} ms of matmuls)"
                       for d in dtypes) + " | - |")
    ref_z = base["z"]
    print(f"| the same: z's cosine to {dtypes[0]} (min over robots) / largest error "
          "(of the largest entry) | " + " | ".join(agreement(runs[d]["z"], ref_z)
                                                   for d in dtypes) + " | - |")
    row(f"cached 2-token update, no grad, {args.shared} programs shared, grouped", "shared_step",
        ms, " ms")
    row("the same, each robot gathering its program's keys (no grouping)", "gathered_step", ms,
        " ms")
    row("cached 2-token update, fwd + bwd", "train", ms, " ms")
    row("f at rest: 2-token update, fwd + bwd to g", "rest_train_pair", ms, " ms")
    row("f at rest, its keys kept: g alone, fwd + bwd to g", "rest_train", ms, " ms")
    row("f at rest, its keys kept: g alone, no grad", "rest_step", ms, " ms")
    row("keeping f's keys and values at rest (once per program)", "rest_keep", ms, " ms")
    m = args.goal_tokens
    if m > 1:
        row(f"cached {m + 1}-token update ({m} goal tokens), no grad, one program per robot",
            "goal_step", ms, " ms")
        row(f"cached {m + 1}-token update ({m} goal tokens), fwd + bwd", "goal_train", ms, " ms")
    if args.deep_goal:
        row("cached 2-token update, g's vector per layer, no grad, one program per robot",
            "deep_step", ms, " ms")
        row("cached 2-token update, g's vector per layer, fwd + bwd", "deep_train", ms, " ms")
    row("prefix encoding (once per trace)", "prefix", ms, " ms")
    row("prefix cache, one program per robot", "own_bytes", lambda b: f"{b / mib:.1f}", " MiB",
        faster=False)
    row(f"prefix cache, {args.shared} shared programs, deduplicated", "dedup_bytes",
        lambda b: f"{b / mib:.1f}", " MiB", faster=False)
    print(f"| prefix cache, {args.shared} shared programs: deduplicated vs one row per robot | "
          + " | ".join(f"{runs[d]['per_robot_bytes'] / runs[d]['dedup_bytes']:.1f}× smaller"
                       for d in dtypes) + " | - |")
    speedups = [f"{runs[d]['full'] / runs[d]['step']:.1f}× faster" for d in dtypes]
    print("| cached update vs full forward | " + " | ".join(speedups) + " | - |")
    print("| max abs difference cached vs full | "
          + " | ".join(f"{runs[d]['err']:.2e}" for d in dtypes) + " | - |")
    print("| max abs difference at rest: f kept vs 2-token | "
          + " | ".join(f"{runs[d]['rest_err']:.2e}" for d in dtypes) + " | - |")
    print("| f at rest, training: f kept vs 2-token | " + " | ".join(
        "n/a" if d == INT8 else f"{runs[d]['rest_train_pair'] / runs[d]['rest_train']:.2f}× faster"
        for d in dtypes) + " | - |")
    last = runs[dtypes[-1]]
    print(f"latent_update_speedup_vs_full_forward={last['full'] / last['step']:.1f}")
    for d in dtypes[1:]:
        print(f"latent_update_{d}_speedup_vs_{dtypes[0]}={base['step'] / runs[d]['step']:.2f}")
    for d in dtypes:
        print(f"latent_update_{d}_matmul_fraction={fraction[d]:.2f}")
    if m > 1:
        print(f"latent_update_goal_tokens_{m}_cost_vs_1={last['goal_step'] / last['step']:.2f}")
    trained = [runs[d] for d in dtypes if d != INT8]  # the dtypes with a backward
    if args.deep_goal:
        print(f"latent_update_deep_goal_cost_vs_paper={last['deep_step'] / last['step']:.2f}")
        if trained:
            print(f"latent_update_deep_goal_train_cost_vs_paper="
                  f"{trained[-1]['deep_train'] / trained[-1]['train']:.2f}")
    if trained:
        print(f"latent_update_at_rest_train_speedup_vs_two_token="
              f"{trained[-1]['rest_train_pair'] / trained[-1]['rest_train']:.2f}")


if __name__ == "__main__":
    main()
