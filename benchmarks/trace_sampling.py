"""Thinking-trace sampling: one prompt per generate call against calls shared by prompts.

    python benchmarks/trace_sampling.py                     # gemma3-270m, 32-token traces
    python benchmarks/trace_sampling.py --engine tiny --prompts 8 --alone 2 --tokens 4

One trace per prompt (``traces.k=1``, what a recipe samples for its programs) of
``--prompts`` training prompts of the seven classes. Baseline: ``generate_traces`` with one
prompt per call (the default, whose regenerated entries reproduce the originals exactly),
timed on the first ``--alone`` prompts. Measured: ``mix_prompts=True``, up to each
``--batch`` size of traces of prompts of one length per call, on the rest; and one sampling
step (temperature, top-k, top-p and the pick) over the engine's whole vocabulary with
transformers' warpers against the same step on the top-k candidates, for the first
``--batch`` size of rows. The generation runs once per ``--dtypes`` entry (``engine.dtype``;
``int8``, the default's last, quantises the LM's decoder linear layers, the language head
stays float32), all in one process. Below each generation row: its achieved fraction of this
CPU's matmul rate at its own linear-layer calls (each layer's rows and dtype as it ran,
recorded by hooks in the timed run, ``precision.linear_calls``, and timed alone in the same
process; int8: int8 by int8 into int32 without the activations' quantisation); per dtype,
how many traces equal the first dtype's (the same seeds) and the share of its tokens before
the first difference. Last lines: ``trace_sampling_<dtype>_one_prompt_matmul_fraction=<f>``
and ``trace_sampling_<dtype>_mixed_matmul_fraction=<f>`` (the fastest batch size),
``trace_sampling_<dtype>_mixed_speedup_vs_<first>=<x>`` and, in the first dtype,
``trace_sampling_mixed_speedup_vs_one_prompt=<ratio>`` (seconds per trace, the fastest
batch size).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import tempfile
import time

import torch

from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.precision import (LM_BENCHMARK_DTYPES_HELP, benchmark_dtypes, cpu_flags,
                                   linear_calls, matmuls_seconds, skipped_dtypes_note)
from compass_rl.language.traces import (TRAINING_CLASSES, SamplingConfig, TraceStore, RowSampler,
                               generate_traces)


def per_trace(engine, prompts, sampling, **kwargs) -> tuple[float, float, dict]:
    """Seconds per trace of ``generate_traces`` on ``prompts`` into a fresh store, the
    achieved fraction of this CPU's matmul rate at the run's linear-layer calls, and the
    traces (``{prompt: token ids}``)."""
    with tempfile.TemporaryDirectory() as scratch:
        store = TraceStore(scratch, engine=engine.identity)
        with linear_calls(engine.model) as calls:
            t0 = time.perf_counter()
            generate_traces(engine, store, prompts, k=1, sampling=sampling, progress=False,
                            **kwargs)
            seconds = time.perf_counter() - t0
        traces = {p: store.get(store.key(p, rose=8, sampling=sampling, seed=0)).token_ids[0]
                  for p in prompts}
    return seconds / len(prompts), matmuls_seconds(calls) / seconds, traces


def agreeing(traces: dict, ref: dict) -> str:
    """How many traces equal ``ref``'s for the same prompt (the same seeds), and the share
    of ``ref``'s tokens before the first difference."""
    same = sum(traces[p] == ref[p] for p in ref)
    lead = [next((i for i, (a, b) in enumerate(zip(traces[p], ref[p])) if a != b),
                 min(len(traces[p]), len(ref[p]))) for p in ref]
    share = sum(lead) / max(sum(len(t) for t in ref.values()), 1)
    return f"{same} of {len(ref)} / {share:.0%}"


def measure(args, dtype: str, prompts: list[str], sampling) -> dict:
    """One prompt per call and each ``--batch`` of mixed prompts, the LM in ``dtype``."""
    engine = make_engine(dataclasses.replace(engine_config(args.engine), dtype=dtype),
                         gradients=False)
    alone = per_trace(engine, prompts[: args.alone], sampling)
    mixed = {b: per_trace(engine, prompts[args.alone:], sampling, batch_size=b,
                          mix_prompts=True) for b in args.batch}
    traces = {**alone[2], **mixed[args.batch[0]][2]}
    vocab = engine.model.get_input_embeddings().weight.shape[0]
    return {"alone": alone[:2], "mixed": {b: m[:2] for b, m in mixed.items()},
            "traces": traces, "vocab": vocab}


def sampler_step_ms(sampling, rows: int, vocab: int, repeats: int = 5) -> tuple[float, float]:
    """Milliseconds of one sampling step over ``vocab`` logits: full warpers, top-k path."""
    sampler = RowSampler(sampling, list(range(rows)), "cpu")
    scores = torch.randn(rows, vocab, generator=torch.Generator().manual_seed(0)) * 3
    u = torch.rand(rows, 1, dtype=torch.float64)
    out = []
    for pick in (lambda: sampler.pick_full(None, scores, u),
                 lambda: sampler.pick_among_top_k(scores, u)):
        pick()
        t0 = time.perf_counter()
        for _ in range(repeats):
            pick()
        out.append((time.perf_counter() - t0) / repeats * 1e3)
    return out[0], out[1]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="gemma3-270m")
    parser.add_argument("--dtypes", default=benchmark_dtypes(int8=True),
                        help=LM_BENCHMARK_DTYPES_HELP)
    parser.add_argument("--prompts", type=int, default=128, help="training prompts, one trace each")
    parser.add_argument("--alone", type=int, default=8,
                        help="of them, sampled one prompt per call (the baseline)")
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 64],
                        help="traces per shared call, one run each")
    parser.add_argument("--tokens", type=int, default=32, help="trace length (max_new_tokens)")
    args = parser.parse_args(argv)
    if not 1 <= args.alone < args.prompts or min(args.batch) < 1 or args.tokens < 1:
        raise SystemExit("need 1 <= --alone < --prompts, --batch >= 1 and --tokens >= 1")
    dtypes = args.dtypes.split(",")
    corpus = build_corpus(0)
    pool = [[p.text for p in corpus.select(split="train", klass=k)] for k in TRAINING_CLASSES]
    turns = itertools.zip_longest(*pool)  # the classes in turn, each until it runs out
    prompts = list(dict.fromkeys(t for group in turns for t in group if t))[: args.prompts]
    sampling = SamplingConfig(max_new_tokens=args.tokens)
    runs = {d: measure(args, d, prompts, sampling) for d in dtypes}
    vocab, rows = runs[dtypes[0]]["vocab"], args.batch[0]
    full, top = sampler_step_ms(sampling, rows, vocab)
    print(f"engine {args.engine}, vocabulary {vocab}, {len(prompts)} prompts, "
          f"{args.tokens}-token traces, {torch.get_num_threads()} threads, CPU {cpu_flags()}; "
          f"baselines: one prompt per call (within a dtype), {dtypes[0]} (across dtypes)"
          f"{skipped_dtypes_note(dtypes)}")
    print("| measure | " + " | ".join(dtypes) + " |\n|---|" + "---|" * len(dtypes))
    fraction = "the same: achieved fraction of this CPU's matmul rate at its linear-layer calls"
    alone = {d: runs[d]["alone"] for d in dtypes}
    print("| one prompt per call (baseline) | "
          + " | ".join(f"{alone[d][0]:.2f} s / trace" for d in dtypes) + " |")
    print(f"| {fraction} | " + " | ".join(f"{alone[d][1]:.0%}" for d in dtypes) + " |")
    for b in args.batch:
        mixed = {d: runs[d]["mixed"][b] for d in dtypes}
        print(f"| prompts of one length share a call (up to {b}) | " + " | ".join(
            f"{mixed[d][0]:.2f} s / trace ({alone[d][0] / mixed[d][0]:.1f}× faster)"
            for d in dtypes) + " |")
        print(f"| {fraction} | " + " | ".join(f"{mixed[d][1]:.0%}" for d in dtypes) + " |")
    ref = runs[dtypes[0]]["traces"]
    print(f"| traces equal to {dtypes[0]}'s / tokens before the first difference | "
          + " | ".join(agreeing(runs[d]["traces"], ref) for d in dtypes) + " |")
    print("\n| measure | value | ratio |\n| --- | --- | --- |")
    print(f"| sampling step, {rows} rows: warpers over the vocabulary | {full:.1f} ms | 1.00× |")
    print(f"| sampling step, {rows} rows: on the top-k candidates | {top:.1f} ms | "
          f"{full / top:.1f}× faster |")
    fastest = {d: min(runs[d]["mixed"].values()) for d in dtypes}
    for d in dtypes:
        print(f"trace_sampling_{d}_one_prompt_matmul_fraction={alone[d][1]:.3g}")
        print(f"trace_sampling_{d}_mixed_matmul_fraction={fastest[d][1]:.3g}")
    for d in dtypes[1:]:
        print(f"trace_sampling_{d}_mixed_speedup_vs_{dtypes[0]}="
              f"{fastest[dtypes[0]][0] / fastest[d][0]:.2f}")
    first = dtypes[0]
    print(f"trace_sampling_mixed_speedup_vs_one_prompt={alone[first][0] / fastest[first][0]:.2f}")


if __name__ == "__main__":
    main()
