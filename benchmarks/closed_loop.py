"""One COMPASS flight at N = 1024 for 30 s on SmolLM2, float32 against bfloat16.

    python benchmarks/closed_loop.py                        # smollm2, N = 1024, 30 s
    python benchmarks/closed_loop.py --engine tiny --robots 64 --duration 5

The full loop (stage ``loop``: f = rest + ψ(π) refreshed at 1 Hz, MAST at 10 Hz) with the
embedded default's modules (MAST 4 x 256, the command reader, ℓ of the engine), flown under
"go east": 300 control and 30 reasoning steps. Timing does not depend on the weights, so
they are the untrained initial ones. Each robot reads one of ``--traces`` programs (the
wrapped prompt, ``--trace-tokens`` trace tokens, the cue). Rows: prefix computation (the
programs through the first ℓ layers, once), latent updates (the two-token steps), the
backbone (MAST tokens + action head), the env, and the rest of the policy (reader, ψ,
bookkeeping), the rollout overhead. The same flight runs once per ``--dtypes`` entry
(``engine.dtype`` and ``compute_dtype`` both set to it; for ``int8``, the default's last
column, the LM's linear layers are int8 and the learned modules float32), the first being the
baseline, in one process. Beside the latent updates: their achieved fraction of this CPU's
matmul rate in that dtype at the step's own linear-layer shapes (measured in the same
process, ``precision.matmul_seconds``; int8: int8 by int8 into int32 without the activations'
quantisation). Last lines: the real-time factor of each (simulated s / wall s of the
flight), ``closed_loop_N1024_30s_<dtype>_latent_matmul_fraction=<f>``,
``closed_loop_N1024_30s_seconds=<s>`` of the last dtype (prefix included) and, per dtype
after the first, ``closed_loop_N1024_30s_bf16_speedup_vs_fp32=<x>`` and
``closed_loop_N1024_30s_int8_speedup_vs_fp32=<x>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from compass_rl.config import EnvConfig, FeedbackConfig, ModelConfig, ReaderConfig
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.evaluation.flight import fly
from compass_rl.modules import unique_programs
from compass_rl.precision import (INT8, LM_BENCHMARK_DTYPES_HELP, benchmark_dtypes, cpu_flags,
                                   keep_freed_memory, linear_shapes, matmul_seconds, profiled,
                                   skipped_dtypes_note, timed)
from compass_rl.policies import PolicySpec, build_policy
from compass_rl.modules.registry import backbone_config


def flight(args, dtype: str) -> dict:
    """Seconds per component of one flight with the LM and the learned modules in ``dtype``
    (int8: the LM's linear layers; the learned modules float32)."""
    totals: dict[str, float] = {}
    engine = make_engine(dataclasses.replace(engine_config(args.engine), dtype=dtype,
                                             ell=args.ell), gradients=False)
    compute = "float32" if dtype == INT8 else dtype
    gen = torch.Generator().manual_seed(0)
    vocab = engine.model.get_input_embeddings().weight.shape[0]
    prompt = engine.prompt_ids("go east")
    cue = engine.tokenizer("The fleet should fly", add_special_tokens=False)["input_ids"]
    programs, _ = unique_programs(
        [prompt + torch.randint(vocab, (args.trace_tokens,), generator=gen).tolist() + cue
         for _ in range(args.traces)] if args.trace_tokens else [prompt + cue])
    schedule = make_schedule(command="go east")
    rows = {schedule.commands[0].prompt_index: list(range(len(programs)))}
    t0 = time.perf_counter()
    policy = build_policy(
        PolicySpec(
            stage="loop",
            backbone=backbone_config("mast"),
            model=ModelConfig(
                context="command", feedback=FeedbackConfig(rest="."), reader=ReaderConfig(anchors=8)
            ),
            compute_dtype=compute,
        ),
        obs_dim=OBS_DIM,
        engine=engine,
        programs=programs,
        rows=rows,
    )
    totals["prefix computation"] = time.perf_counter() - t0
    policy.eval()
    env = make_env(config=EnvConfig(n_agents=args.robots, batch_size=1), schedule=schedule)
    policy.reasoner.step = timed(policy.reasoner.step, totals, "latent updates")
    policy.backbone.tokens = timed(policy.backbone.tokens, totals, "backbone")
    policy.backbone.act = timed(policy.backbone.act, totals, "backbone")
    policy.forward = timed(policy.forward, totals, "policy")
    env._step = timed(env._step, totals, "env")
    t0 = time.perf_counter()
    with profiled(args.profile and dtype == args.dtypes.split(",")[-1], f"flight, {dtype}"):
        rollout = fly(env, policy, duration=args.duration)
    t_flight = time.perf_counter() - t0
    env.close()
    totals["rest of the policy"] = (totals.pop("policy") - totals["latent updates"]
                                    - totals["backbone"])
    totals["rollout overhead (torchrl, tensordicts)"] = t_flight - sum(
        totals[k] for k in totals if k != "prefix computation")
    totals["total"] = totals["prefix computation"] + t_flight
    totals["steps"] = rollout.shape[1]
    totals["programs"] = (len(programs), len(programs[0]))
    totals["ell"] = engine.ell
    shapes = linear_shapes(engine.decoder().layers[: engine.ell],
                           args.robots * policy.reasoner.loop_tokens)
    totals["matmul per reasoning step"] = matmul_seconds(shapes, engine.precision)
    return totals


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="smollm2")
    parser.add_argument("--ell", type=int, default=None, help="extraction depth; default L")
    parser.add_argument("--robots", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of flight")
    parser.add_argument("--traces", type=int, default=1, help="distinct programs in the fleet")
    parser.add_argument("--trace-tokens", type=int, default=0,
                        help="trace tokens per program (the default config has none)")
    parser.add_argument("--dtypes", default=benchmark_dtypes(int8=True),
                        help=LM_BENCHMARK_DTYPES_HELP)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--profile", action="store_true",
                        help="print torch.profiler's top 10 ops of the last dtype's flight")
    args = parser.parse_args(argv)
    keep_freed_memory()
    if args.robots < 1 or args.duration <= 0 or args.traces < 1 or args.trace_tokens < 0:
        raise SystemExit("--robots and --traces must be >= 1, --duration > 0, "
                         "--trace-tokens >= 0")
    dtypes = args.dtypes.split(",")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    runs = {d: flight(args, d) for d in dtypes}
    first = runs[dtypes[0]]
    steps = first["steps"]
    reasoning = -(-steps // 10)
    n_prog, n_tok = first["programs"]
    print(f"engine {args.engine} (ell={first['ell']}), N = {args.robots}, {args.duration:g} s: "
          f"{steps} control and {reasoning} reasoning steps, {n_prog} program(s) of {n_tok} "
          f"tokens, {torch.get_num_threads()} threads, CPU {cpu_flags()}; engine load not "
          f"counted; baseline: {dtypes[0]} in the same process{skipped_dtypes_note(dtypes)}"
          + ("; int8: the LM's linear layers, the learned modules float32" if INT8 in dtypes
             else ""))
    print("| component | " + " | ".join(f"{d} s (per step)" for d in dtypes) + " |")
    print("|---|" + "---|" * len(dtypes))
    per = {"prefix computation": 1, "latent updates": reasoning}
    for name in ("prefix computation", "latent updates", "backbone", "env", "rest of the policy",
                 "rollout overhead (torchrl, tensordicts)", "total"):
        cells = []
        for d in dtypes:
            t = runs[d][name]
            n = per.get(name, steps)
            cells.append(f"{t:.1f}" + ("" if name in ("total", "prefix computation")
                                       else f" ({t / n * 1e3:.1f} ms)"))
        print(f"| {name} | " + " | ".join(cells) + " |")
    fraction = {d: runs[d]["matmul per reasoning step"] * reasoning / runs[d]["latent updates"]
                for d in dtypes}
    print("| latent updates: achieved fraction of this CPU's matmul rate at their shapes | "
          + " | ".join(f"{fraction[d]:.0%} ({runs[d]['matmul per reasoning step'] * 1e3:.1f} ms "
                       "of matmuls per step)" for d in dtypes) + " |")
    rtf = {d: args.duration / (runs[d]["total"] - runs[d]["prefix computation"]) for d in dtypes}
    print("| real-time factor (flight s / wall s, prefix excluded) | "
          + " | ".join(f"{rtf[d]:.2f}" for d in dtypes) + " |")
    tag = f"closed_loop_N{args.robots}_{args.duration:g}s"
    for d in dtypes:
        print(f"{tag}_{d}_real_time_factor={rtf[d]:.2f}")
    for d in dtypes:
        print(f"{tag}_{d}_latent_matmul_fraction={fraction[d]:.2f}")
    last = dtypes[-1]
    print(f"{tag}_seconds={runs[last]['total']:.1f}")
    short = {"bfloat16": "bf16", "float32": "fp32", "float16": "fp16"}
    for d in dtypes[1:]:
        print(f"{tag}_{short.get(d, d)}_speedup_vs_{short.get(dtypes[0], dtypes[0])}="
              f"{first['total'] / runs[d]['total']:.2f}")


if __name__ == "__main__":
    main()
