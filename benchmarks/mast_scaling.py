"""MAST forward time and peak memory against N on its three neighbour paths.

    python benchmarks/mast_scaling.py
    python benchmarks/mast_scaling.py --sizes 64 256 --dense-up-to 256

The paper's MAST (4 layers, hidden 256, 8 heads, λ = 96 m, r_c = 4 m, at most 32
neighbours) on one fleet at the paper's initial density (0.25 robots/m² on a disk), with a
576-wide z (SmolLM2's d_LM), forward only, no gradient (as executed). Paths: dense (N x N
masks), sparse (per-robot neighbour lists) and block (dense attention within blocks of
nearby robots, what ``auto`` runs from ``sparse_from``). Baselines: the dense path at the
same N; the sparse path for the block path; each path in float32 for its bfloat16
autocast (``compute_dtype``) column. Peak memory is the peak of live tensor storage during
the forward (compass_rl.memory.PeakTensorMemory; weights and inputs excluded). One
process. Beside each path and dtype: the forward's achieved fraction of this CPU's matmul
rate at the forward's own matmuls (every matmul it runs, linear layers and attention,
recorded in the peak-memory pass and timed alone in the same process,
``precision.MatmulRecorder``), also printed for the last N as
``mast_<path>_N<n>_<dtype>_matmul_fraction=<f>``; the last lines are
``mast_block_N4096_peak_mib=<MiB>``,
``mast_block_N4096_speedup_vs_sparse=<x>`` and the bf16 speed-up of each path at N = 4096
(bf16 runs by default where the CPU multiplies it natively, see ``--dtypes``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from tensordict import TensorDict

from compass_rl.memory import PeakTensorMemory
from compass_rl.modules import MastConfig, make_backbone
from compass_rl.precision import (BENCHMARK_DTYPES_HELP, MatmulRecorder, benchmark_dtypes,
                                   cpu_flags, keep_freed_memory, matmuls_seconds,
                                   skipped_dtypes_note)


def fleet(n: int, context_dim: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    radius = (n / 0.25 / torch.pi) ** 0.5 * torch.rand(n, generator=gen).sqrt()
    angle = torch.rand(n, generator=gen) * 2 * torch.pi
    pos = torch.stack([radius * angle.cos(), radius * angle.sin()], -1)
    return TensorDict({"agents": {"context": torch.randn(1, n, context_dim, generator=gen),
                                  "observation": torch.randn(1, n, 5, generator=gen),
                                  "position": pos[None]}}, batch_size=[1])


@torch.no_grad()
def measure(policy, td, repeats: int) -> tuple[float, float, torch.Tensor, float]:
    """Best forward time, peak MiB, the actions, and the achieved fraction of this CPU's
    matmul rate at the forward's own matmuls (recorded in the peak-memory pass)."""
    with PeakTensorMemory() as mem, MatmulRecorder() as rec:
        out = policy(td.clone())["agents", "action"]
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy(td.clone())
        best = min(best, time.perf_counter() - t0)
    return best, mem.peak_mib, out, matmuls_seconds(rec.shapes, repeats=repeats) / best


def fleet_row(paths: dict, n: int, args, low: bool) -> tuple[str, dict]:
    """One table row at ``n`` robots and its figures: ``{(path, dtype): measure(...)}``."""
    td = fleet(n, args.context_dim)
    row = {}
    for mode in ("sparse", "block"):
        row[mode, "float32"] = measure(paths[mode], td, args.repeats)
        if low:
            paths[mode].compute_dtype = torch.bfloat16
            row[mode, "bfloat16"] = measure(paths[mode], td, args.repeats)
            paths[mode].compute_dtype = torch.float32
    (t_s, m_s, out_s, f_s), (t_k, m_k, out_k, f_k) = (row["sparse", "float32"],
                                                      row["block", "float32"])
    diff = float((out_k - out_s).abs().max())
    if n <= args.dense_up_to:
        row["dense", "float32"] = t_d, m_d, out_d, f_d = measure(paths["dense"], td,
                                                                 max(1, args.repeats - 1))
        diff = max(diff, float((out_d - out_s).abs().max()))
        dense = f"{t_d * 1e3:.1f}", f"{m_d:.1f}", f"{m_d / m_k:.1f}×", f"{f_d:.0%}"
    else:
        dense = "-", "-", "-", "-"
    bf16 = "- | - | - | - | -"
    if low:
        (t_sb, _, _, f_sb), (t_kb, _, out_kb, f_kb) = (row["sparse", "bfloat16"],
                                                       row["block", "bfloat16"])
        bf16 = (f"{t_sb * 1e3:.1f} | {t_kb * 1e3:.1f} | {t_k / t_kb:.2f}× | "
                f"{float((out_kb - out_k).abs().max()):.1e} | {f_sb:.0%} / {f_kb:.0%}")
    return (f"| {n} | {dense[0]} | {t_s * 1e3:.1f} | {t_k * 1e3:.1f} | {t_s / t_k:.2f}× | "
            f"{dense[1]} | {m_s:.1f} | {m_k:.1f} | {dense[2]} | {diff:.1e} | "
            f"{dense[3]} / {f_s:.0%} / {f_k:.0%} | {bf16} |"), row


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024, 2048, 4096])
    parser.add_argument("--dense-up-to", type=int, default=4096,
                        help="largest N run on the dense path")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--context-dim", type=int, default=576)
    parser.add_argument("--dtypes", default=benchmark_dtypes(), help=BENCHMARK_DTYPES_HELP)
    args = parser.parse_args(argv)
    low = "bfloat16" in args.dtypes.split(",")
    keep_freed_memory()
    base = MastConfig()
    paths = {mode: make_backbone(dataclasses.replace(base, neighbor_mode=mode),
                                 context_dim=args.context_dim, obs_dim=5)
             for mode in ("dense", "sparse", "block")}
    for bb in paths.values():
        bb.load_state_dict(paths["dense"].state_dict())
    print(f"MAST {base.layers} layers, hidden {base.hidden}, {base.heads} heads, r_c {base.r_c} m, "
          f"k <= {base.max_neighbors}; {torch.get_num_threads()} threads, CPU {cpu_flags()}; "
          "baselines: the dense path (float32), the sparse path (block column), float32 "
          f"(bf16 columns); matmul fraction: of this CPU's rate at the forward's own matmuls"
          f"{skipped_dtypes_note(args.dtypes.split(','))}")
    print("| N | dense ms | sparse ms | block ms | block vs sparse | dense peak MiB | "
          "sparse peak MiB | block peak MiB | memory ratio dense/block | max abs diff | "
          "dense / sparse / block matmul fraction | sparse bf16 ms | block bf16 ms | "
          "block bf16 speed-up | bf16 max abs diff | bf16 sparse / block matmul fraction |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        line, row = fleet_row(paths, n, args, low)
        print(line)
    for (mode, dtype), (*_, fraction) in sorted(row.items()):
        print(f"mast_{mode}_N{n}_{dtype}_matmul_fraction={fraction:.3g}")
    print(f"mast_block_N{n}_peak_mib={row['block', 'float32'][1]:.1f}")
    t_s, t_k = row["sparse", "float32"][0], row["block", "float32"][0]
    print(f"mast_block_N{n}_speedup_vs_sparse={t_s / t_k:.2f}")
    if low:
        for mode, t in (("sparse", t_s), ("block", t_k)):
            print(f"mast_{mode}_N{n}_bf16_speedup_vs_fp32={t / row[mode, 'bfloat16'][0]:.2f}")


if __name__ == "__main__":
    main()
