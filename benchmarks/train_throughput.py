"""Training updates per second at the demo's sizes, float32 against bfloat16.

    python benchmarks/train_throughput.py                 # smollm2, N = 64, MAST 4 x 256
    python benchmarks/train_throughput.py --engine tiny --updates 2

Each stage of ``make demo`` is timed on the same data: one DAgger round of 4 fleets of 64
robots (10 s episodes, the expert flying) fills the buffer, then ``--updates`` optimiser
steps run (after one warm-up) with the demo's batches: ``oracle`` 80 independent
fleet-steps, ``language`` 4 slices of 2 reasoning steps, ``loop`` (TBPTT through
z -> MAST -> ψ -> f -> z) 2 slices. The LM (``engine.dtype``) and the learned modules
(``compute_dtype``) run in each of ``--dtypes``, the first being the baseline, in one
process. Below each stage: its achieved fraction of this CPU's matmul rate in that dtype at
the update's own matmuls (every matmul of one update, forward and backward, recorded in the
warm-up update and timed alone in the same process, ``precision.MatmulRecorder``), also
printed as ``train_updates_<stage>_<dtype>_matmul_fraction=<f>``. The last line is
``train_updates_bf16_speedup_vs_fp32=<x>`` (the loop stage).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import torch

from compass_rl.config import EnvConfig, FeedbackConfig, ModelConfig, ReaderConfig
from compass_rl.language.corpus import build_corpus
from compass_rl.training.dagger import DAggerCollector, make_buffer
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.expert import EXPERTS
from compass_rl.evaluation.flight import make_expert
from compass_rl.precision import (BENCHMARK_DTYPES_HELP, MatmulRecorder, benchmark_dtypes,
                                   cpu_flags, keep_freed_memory, matmuls_seconds, profiled,
                                   skipped_dtypes_note)
from compass_rl.training.tbptt import TBPTTTrainer
from compass_rl.training.aids import balance_classes
from compass_rl.language.draws import draw_prompts
from compass_rl.policies import PolicySpec, build_policy, load_programs
from compass_rl.language.traces import SamplingConfig, TraceStore
from compass_rl.modules.registry import backbone_config

#: stage -> (slice length in control steps, slices per update): the demo's batches.
BATCHES = {"oracle": (1, 80), "language": (20, 4), "loop": (20, 2)}


def updates_per_second(stage: str, dtype: str, args, prompts, scratch) -> tuple[float, float]:
    """Updates per second of ``stage`` in ``dtype``, and the seconds this CPU takes for one
    update's own matmuls (recorded in the warm-up update)."""
    engine = programs = rows = None
    if stage != "oracle":
        engine = make_engine(dataclasses.replace(engine_config(args.engine), dtype=dtype))
        store = TraceStore(f"{scratch}/traces-{dtype}", engine=engine.identity)
        programs, rows, _ = load_programs(engine, store, prompts, k=1,
                                          sampling=SamplingConfig(max_new_tokens=0), seed=0,
                                          cue="The fleet should fly")
    policy = build_policy(
        PolicySpec(
            stage=stage,
            backbone=backbone_config("mast"),
            model=ModelConfig(
                context="command", feedback=FeedbackConfig(rest="."), reader=ReaderConfig(anchors=8)
            ),
            compute_dtype=dtype,
        ),
        obs_dim=OBS_DIM,
        engine=engine,
        programs=programs,
        rows=rows,
    )
    slice_steps, slices = BATCHES[stage]
    env = make_env(config=EnvConfig(n_agents=args.robots, batch_size=4),
                   schedule=make_schedule(command="go east"))
    expert = make_expert(config=EXPERTS["neighbour"],
                         env_config=env.config, relabel=True)
    buffer = make_buffer(capacity=2000, slice_steps=slice_steps, batch_slices=slices,
                         scratch_dir=f"{scratch}/buffer-{stage}-{dtype}")
    collector = DAggerCollector(env=env, learner=policy, expert=expert, buffer=buffer,
                                prompts=balance_classes(prompts), episode_steps=100,
                                store_feedback=stage == "loop")
    collector.collect(beta=1.0, generator=torch.Generator().manual_seed(0))
    params = [q for q in policy.parameters() if q.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4)
    trainer = TBPTTTrainer(policy=policy, optimizer=optimizer, scheduler=None,
                           slice_steps=slice_steps, a_max=env.config.a_max,
                           aux_weight=0.0 if stage == "oracle" else 10.0)
    batch = buffer.sample()  # outside the recorder: the buffer's memory-mapped tensors
    with MatmulRecorder() as matmuls:
        trainer.step(batch)  # warm-up
    t0 = time.perf_counter()
    with profiled(args.profile == stage and dtype == args.dtypes.split(",")[-1],
                  f"{args.updates} {stage} updates, {dtype}"):
        for _ in range(args.updates):
            trainer.step(buffer.sample())
    rate = args.updates / (time.perf_counter() - t0)
    env.close()
    return rate, matmuls_seconds(matmuls.shapes)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="smollm2")
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--updates", type=int, default=5)
    parser.add_argument("--dtypes", default=benchmark_dtypes(),
                        help=BENCHMARK_DTYPES_HELP)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--profile", choices=sorted(BATCHES), default=None,
                        help="print torch.profiler's top 10 ops of this stage's updates "
                             "(last dtype)")
    args = parser.parse_args(argv)
    keep_freed_memory()
    if args.updates < 1 or args.robots < 2:
        raise SystemExit("--updates must be >= 1 and --robots >= 2")
    if args.threads:
        torch.set_num_threads(args.threads)
    dtypes = args.dtypes.split(",")
    prompts = draw_prompts(build_corpus(0), classes=["plain", "abbreviation", "hold"],
                           split="train", per_class=4, seed=0)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as scratch:
        runs = {(s, d): updates_per_second(s, d, args, prompts, scratch)
                for s in BATCHES for d in dtypes}
    rates = {key: rate for key, (rate, _) in runs.items()}
    fraction = {key: rate * matmul for key, (rate, matmul) in runs.items()}
    print(f"engine {args.engine}, N = {args.robots}, 4 fleets, MAST 4 x 256, {args.updates} "
          f"updates each, {torch.get_num_threads()} threads, CPU {cpu_flags()}; baseline: "
          f"{dtypes[0]} in the same process{skipped_dtypes_note(dtypes)}")
    print("| stage (batch) | " + " | ".join(f"{d} updates/s" for d in dtypes) + " | ratio |")
    print("|---|" + "---|" * (len(dtypes) + 1))
    for stage, (length, slices) in BATCHES.items():
        batch = f"{slices} fleet-steps" if length == 1 else f"{slices} slices of {length} steps"
        cells = [f"{rates[stage, d]:.2f}" for d in dtypes]
        ratio = rates[stage, dtypes[-1]] / rates[stage, dtypes[0]]
        print(f"| {stage} ({batch}) | " + " | ".join(cells) + f" | {ratio:.2f}× |")
        print("| the same: achieved fraction of this CPU's matmul rate at its matmuls | "
              + " | ".join(f"{fraction[stage, d]:.0%} ({runs[stage, d][1] * 1e3:.0f} ms of "
                           "matmuls per update)" for d in dtypes) + " | - |")
    for (stage, d), f in fraction.items():
        print(f"train_updates_{stage}_{d}_matmul_fraction={f:.3g}")
    short = {"bfloat16": "bf16", "float32": "fp32"}
    if len(dtypes) > 1:
        print(f"train_updates_{short.get(dtypes[-1], dtypes[-1])}_speedup_vs_"
              f"{short.get(dtypes[0], dtypes[0])}="
              f"{rates['loop', dtypes[-1]] / rates['loop', dtypes[0]]:.2f}")


if __name__ == "__main__":
    main()
