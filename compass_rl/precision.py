"""Compute dtypes: what ``auto`` means on this machine, and autocast for the small modules.

Two settings choose precision. ``engine.dtype`` covers the frozen LM: its weights, the prefix
cache and the latent step (bf16 there is a module dtype: the weights are cast once).
``compute_dtype`` covers the learned modules (backbone, reader, ψ), which keep float32
master weights for the optimiser and run their matmuls under ``torch.autocast``. Both
default to ``auto``: bfloat16 where the hardware multiplies it natively (CUDA with bf16,
a CPU with AMX or AVX512-BF16), float32 elsewhere.

Examples:
    >>> resolve_dtype("float32")
    torch.float32
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import resource
import warnings

import torch

#: Stated tolerance of the cached bfloat16 reasoning step against the full program in
#: bfloat16: the cosine of every robot's z, and the largest absolute error relative to the
#: largest entry (measured: SmolLM2 cosine 0.9988-0.9995 and 1.2-1.3 %; Gemma 3 270M,
#: whose states are twice as large, cosine 0.9995 and 2.8 %, i.e. 4 bf16 steps of its
#: largest entries). float32 agrees to 1e-4.
BF16_STEP_COSINE, BF16_STEP_REL = 0.998, 0.04

#: How much slower a bf16 matmul runs than float32 on a CPU without bf16 units (AVX2 AMD
#: EPYC, 2 threads, 2048x576 @ 576x1536: 58-78 ms in float32, 3.5 s in bfloat16).
EMULATED_BF16_SLOWDOWN = 50

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
#: Accepted settings; ``auto`` resolves through :func:`resolve_dtype`.
DTYPE_CHOICES = ("auto", *DTYPES)


def native_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` multiplies bfloat16 natively: CUDA with bf16 support, or a CPU with
    AMX tiles or AVX512-BF16."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return device.type == "cpu" and bool(cpu_bf16_units())


#: The CPU's bf16 matrix units and the torch probes that detect them.
_CPU_BF16_PROBES = (("amx", "_is_amx_tile_supported"),
                    ("avx512_bf16", "_is_avx512_bf16_supported"))


def cpu_bf16_units() -> list[str]:
    """Names of the bf16 matrix units torch detects on this CPU."""
    return [name for name, probe in _CPU_BF16_PROBES
            if getattr(torch.cpu, probe, lambda: False)()]


def resolve_dtype(name: str, device: str | torch.device = "cpu") -> torch.dtype:
    """The torch dtype of a setting: ``auto`` is bfloat16 where :func:`native_bf16`, float32
    elsewhere.

    Raises:
        ValueError: an unknown name.
    """
    if name == "auto":
        return torch.bfloat16 if native_bf16(device) else torch.float32
    if name not in DTYPES:
        raise ValueError(f"dtype {name!r} is unknown: choose one of {DTYPE_CHOICES}")
    if name == "bfloat16" and torch.device(device).type == "cpu" and not native_bf16(device):
        _warn_emulated_bf16()
    return DTYPES[name]


@functools.cache
def _warn_emulated_bf16() -> None:
    """One warning per process: bfloat16 asked for on a CPU that emulates it."""
    warnings.warn(
        f"dtype=bfloat16 on this CPU ({torch.backends.cpu.get_cpu_capability()}, no AMX or "
        f"AVX512-BF16) emulates its matmuls, about {EMULATED_BF16_SLOWDOWN}x slower than "
        "float32: set the dtype to auto (float32 on this CPU)", RuntimeWarning, stacklevel=3)


#: ``--dtypes`` help of the benchmarks that compare dtypes.
BENCHMARK_DTYPES_HELP = ("comma-separated, the first is the baseline (default: float32,bfloat16 "
                         "where the CPU has bf16 units, else float32)")


def benchmark_dtypes() -> str:
    """The benchmarks' default ``--dtypes``: float32 and bfloat16 where the CPU multiplies
    bf16 natively, float32 alone elsewhere (where bf16 is emulated, see
    :data:`EMULATED_BF16_SLOWDOWN`)."""
    return "float32,bfloat16" if native_bf16("cpu") else "float32"


def skipped_dtypes_note(dtypes: list[str]) -> str:
    """A benchmark header's note when bfloat16 was left out because this CPU emulates it."""
    if "bfloat16" in dtypes or native_bf16("cpu"):
        return ""
    return (f"; bfloat16 not run: this CPU emulates it (about {EMULATED_BF16_SLOWDOWN}x slower "
            "than float32), --dtypes float32,bfloat16 runs it anyway")


#: ``engine.kernels`` settings: ``auto`` compiles the LM's elementwise blocks on the CPU
#: (:mod:`compass_rl.language.lm_kernels`), ``eager`` never, ``compiled`` everywhere.
KERNEL_CHOICES = ("auto", "compiled", "eager")


def resolve_kernels(name: str, device: str | torch.device = "cpu") -> bool:
    """Whether ``engine.kernels=name`` compiles on ``device``.

    Raises:
        ValueError: an unknown name.
    """
    if name not in KERNEL_CHOICES:
        raise ValueError(f"engine.kernels={name!r} is unknown: choose one of {KERNEL_CHOICES}")
    return name == "compiled" or (name == "auto" and torch.device(device).type == "cpu")


def dtype_name(dtype: torch.dtype) -> str:
    """``torch.bfloat16`` -> ``"bfloat16"``."""
    return str(dtype).removeprefix("torch.")


def cpu_flags() -> str:
    """The CPU's matrix features torch sees (for benchmark headers)."""
    units = "+".join(cpu_bf16_units()) or "no bf16 units"
    return f"{torch.backends.cpu.get_cpu_capability()} {units}"


def autocast(dtype: torch.dtype, device: torch.device | str = "cpu"):
    """``torch.autocast`` to ``dtype`` on ``device``'s type; a no-op for float32."""
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def reuse_weight_casts():
    """Keep autocast's low-precision copy of each weight for the whole block.

    Every :func:`autocast` region otherwise casts the float32 weights it multiplies anew
    (autocast drops its cast cache on leaving its outermost region); inside this block,
    which enables no autocast itself, later regions reuse the first cast (autocast's nesting
    count, and so its cache, is shared by every device type). Only for blocks in which no
    weight changes: flights (evaluation included), DAgger collection, live sessions.
    """
    return torch.autocast("cpu", enabled=False)


def peak_rss_gb() -> float:
    """This process's peak resident memory so far, in GB (10^9 bytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


@contextlib.contextmanager
def profiled(enabled: bool, title: str, *, top: int = 10):
    """Run the block under ``torch.profiler`` and print its ``top`` ops by self CPU time
    (a no-op when not ``enabled``)."""
    if not enabled:
        yield
        return
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        yield
    print(f"top {top} ops by self CPU time: {title}")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))


#: glibc ``mallopt`` parameters: ``M_TRIM_THRESHOLD`` and ``M_MMAP_THRESHOLD``.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory(mmap_threshold_mb: int = 256, trim_threshold_mb: int = 1024) -> bool:
    """Let glibc's allocator keep freed blocks for reuse instead of returning them to the
    system after every tensor.

    By default glibc serves blocks above 128 kB-32 MB with ``mmap`` and unmaps them on
    ``free``, so every activation of a fleet-sized tensor page-faults its memory in again;
    on 2 cores that costs 10-25 % of a reasoning step and of a MAST forward
    (``benchmarks/closed_loop.py``). Raising both thresholds keeps such blocks in the heap.
    Peak memory is unchanged; memory freed at the top of the heap is returned once more
    than ``trim_threshold_mb`` is free. Returns False where the C library is not glibc.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold_mb << 20)
                and mallopt(_M_TRIM_THRESHOLD, trim_threshold_mb << 20))
