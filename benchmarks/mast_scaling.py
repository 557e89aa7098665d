"""MAST forward time and peak memory against N, dense (N x N) against sparse (neighbour lists).

    python benchmarks/mast_scaling.py
    python benchmarks/mast_scaling.py --sizes 64 256 --dense-up-to 256

The paper's MAST (4 layers, hidden 256, 8 heads, λ = 96 m, r_c = 4 m, at most 32
neighbours) on one fleet at the paper's initial density (0.25 robots/m² on a disk), with a
576-wide z (SmolLM2's d_LM), forward only, no gradient (as executed). Baseline: the dense
path at the same N; the sparse path also runs under bfloat16 autocast (``compute_dtype``),
against its float32 time. Peak memory is the peak of live tensor storage during the
forward (compass_rl.memory.PeakTensorMemory; weights and inputs excluded). One process; the
last lines are ``mast_sparse_N4096_peak_mib=<MiB>`` and
``mast_sparse_N4096_bf16_speedup_vs_fp32=<x>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from tensordict import TensorDict

from compass_rl.memory import PeakTensorMemory
from compass_rl.modules import MastConfig, make_backbone
from compass_rl.precision import cpu_flags, keep_freed_memory


def fleet(n: int, context_dim: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    radius = (n / 0.25 / torch.pi) ** 0.5 * torch.rand(n, generator=gen).sqrt()
    angle = torch.rand(n, generator=gen) * 2 * torch.pi
    pos = torch.stack([radius * angle.cos(), radius * angle.sin()], -1)
    return TensorDict({"agents": {"z": torch.randn(1, n, context_dim, generator=gen),
                                  "observation": torch.randn(1, n, 5, generator=gen),
                                  "position": pos[None]}}, batch_size=[1])


@torch.no_grad()
def measure(policy, td, repeats: int) -> tuple[float, float, torch.Tensor]:
    with PeakTensorMemory() as mem:
        out = policy(td.clone())["agents", "action"]
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy(td.clone())
        best = min(best, time.perf_counter() - t0)
    return best, mem.peak_mib, out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024, 2048, 4096])
    parser.add_argument("--dense-up-to", type=int, default=4096,
                        help="largest N run on the dense path")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--context-dim", type=int, default=576)
    args = parser.parse_args(argv)
    keep_freed_memory()
    base = MastConfig()
    dense = make_backbone(dataclasses.replace(base, neighbor_mode="dense"),
                          context_dim=args.context_dim, obs_dim=5)
    sparse = make_backbone(dataclasses.replace(base, neighbor_mode="sparse"),
                           context_dim=args.context_dim, obs_dim=5)
    sparse.load_state_dict(dense.state_dict())
    print(f"MAST {base.layers} layers, hidden {base.hidden}, {base.heads} heads, r_c {base.r_c} m, "
          f"k <= {base.max_neighbors}; {torch.get_num_threads()} threads, CPU {cpu_flags()}; "
          "baselines: the dense path (float32), the sparse path in float32 (bf16 column)")
    print("| N | dense ms | sparse ms | time ratio | dense peak MiB | sparse peak MiB | "
          "memory ratio | max abs diff | sparse bf16 ms | bf16 speed-up | bf16 max abs diff |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    last = None
    for n in args.sizes:
        td = fleet(n, args.context_dim)
        t_s, m_s, out_s = measure(sparse, td, args.repeats)
        sparse.compute_dtype = torch.bfloat16
        t_b, _, out_b = measure(sparse, td, args.repeats)
        sparse.compute_dtype = torch.float32
        low = (f"{t_b * 1e3:.1f} | {t_s / t_b:.2f}× | "
               f"{float((out_b - out_s).abs().max()):.1e}")
        last = (n, m_s, t_s / t_b)
        if n <= args.dense_up_to:
            t_d, m_d, out_d = measure(dense, td, max(1, args.repeats - 1))
            diff = float((out_d - out_s).abs().max())
            print(f"| {n} | {t_d * 1e3:.1f} | {t_s * 1e3:.1f} | {t_d / t_s:.1f}× | {m_d:.1f} | "
                  f"{m_s:.1f} | {m_d / m_s:.1f}× | {diff:.1e} | {low} |")
        else:
            print(f"| {n} | - | {t_s * 1e3:.1f} | - | - | {m_s:.1f} | - | - | {low} |")
    n, peak, speedup = last
    print(f"mast_sparse_N{n}_peak_mib={peak:.1f}")
    print(f"mast_sparse_N{n}_bf16_speedup_vs_fp32={speedup:.2f}")


if __name__ == "__main__":
    main()
