"""Latent update with a cached prefix against a full forward of the whole program.

    python benchmarks/lm_latent.py                      # smollm2, N = 64, ~200-token prefixes
    python benchmarks/lm_latent.py --engine tiny --robots 8 --prefix 40

Baseline: a full forward of every robot's program [P ‖ T ‖ f ‖ g] through the first ℓ
layers (what a reasoner without a prefix cache runs at every reasoning step). Measured: the
two-token step against the cached prefix (no gradient, as executed on a robot; forward +
backward as in training shown too), and the prefix cache's memory when every robot reads
its own program and when ``--shared`` programs are shared by the fleet (deduplicated)
against one cache row per robot. Prefixes are the engine's real wrapped prompt followed by
random trace tokens (timing does not depend on their content). One process, one table; the
last line is ``latent_update_speedup_vs_full_forward=<ratio>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from compass_rl.engines import engine_config, make_engine
from compass_rl.modules.reasoner import LMReasoner, unique_programs


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="smollm2")
    parser.add_argument("--ell", type=int, default=None, help="extraction depth; default L")
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--prefix", type=int, default=200, help="tokens of P ‖ T")
    parser.add_argument("--shared", type=int, default=8, help="distinct programs when shared")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    engine = make_engine(dataclasses.replace(engine_config(args.engine), ell=args.ell))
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
    t0 = time.perf_counter()
    reasoner.set_programs(own)
    t_prefix = time.perf_counter() - t0
    own_bytes = reasoner.prefix.nbytes

    with torch.no_grad():
        t_full = _best_of(lambda: reasoner.full_forward(f, own), max(1, args.repeats - 1))
        t_step = _best_of(lambda: reasoner.step(f, index), args.repeats)
        err = float((reasoner.step(f, index) - reasoner.full_forward(f, own)).abs().max())
    f_grad = f.clone().requires_grad_(True)

    def train_step():
        reasoner.step(f_grad, index).square().mean().backward()

    t_train = _best_of(train_step, args.repeats)

    shared, shared_index = unique_programs([p for p in programs(args.shared)
                                            for _ in range(args.robots // args.shared)])
    dedup_bytes = reasoner.encode(shared).nbytes
    per_robot_bytes = dedup_bytes * len(shared_index) // len(shared)

    mib = 2 ** 20
    name = f"{engine.config.name}, ell={engine.ell}/{engine.num_layers}"
    print(f"engine {name}, {args.robots} robots, {args.prefix}-token prefixes, "
          f"{torch.get_num_threads()} threads; baseline: full forward of the program")
    print("| measure | value | ratio vs baseline |\n|---|---|---|")
    print(f"| full forward [P‖T‖f‖g] (baseline) | {t_full * 1e3:.0f} ms | 1.0 |")
    print(f"| cached 2-token update, no grad | {t_step * 1e3:.1f} ms | {t_full / t_step:.1f}× faster |")
    print(f"| cached 2-token update, fwd + bwd | {t_train * 1e3:.1f} ms | "
          f"{t_full / t_train:.1f}× faster |")
    print(f"| prefix encoding (once per trace) | {t_prefix * 1e3:.0f} ms | - |")
    print(f"| max abs difference cached vs full | {err:.2e} | - |")
    print(f"| prefix cache, one program per robot | {own_bytes / mib:.1f} MiB | - |")
    print(f"| prefix cache, {args.shared} shared programs, one row per robot | "
          f"{per_robot_bytes / mib:.1f} MiB | 1.0 |")
    print(f"| prefix cache, {args.shared} shared programs, deduplicated | "
          f"{dedup_bytes / mib:.1f} MiB | {per_robot_bytes / dedup_bytes:.1f}× smaller |")
    print(f"latent_update_speedup_vs_full_forward={t_full / t_step:.1f}")


if __name__ == "__main__":
    main()
