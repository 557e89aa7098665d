"""Compute dtypes: what ``auto`` means on this machine, and autocast for the small modules.

Two settings choose precision. ``engine.dtype`` covers the frozen LM: its weights, the prefix
cache and the latent step (bf16 there is a module dtype: the weights are cast once; ``int8``
quantises the LM's linear layers and keeps the rest float32, :mod:`compass_rl.language.quantize`).
``compute_dtype`` covers the learned modules (backbone, reader, ψ), which keep float32
master weights for the optimiser and run their matmuls under ``torch.autocast``. Both
default to ``auto``: bfloat16 where the hardware multiplies it natively (CUDA with bf16,
a CPU with AMX or AVX512-BF16), float32 elsewhere; for the LM of a use that takes no
gradient through it (flights, evaluation, the live page: :func:`without_lm_gradients`),
``auto`` is int8 on a CPU without bf16 units (:func:`resolve_engine_dtype`).

Examples:
    >>> resolve_dtype("float32")
    torch.float32
"""

from __future__ import annotations

import collections
import contextlib
import contextvars
import ctypes
import ctypes.util
import functools
import resource
import time
import warnings

import torch
from torch.utils._python_dispatch import TorchDispatchMode

#: Stated tolerance of the cached bfloat16 reasoning step against the full program in
#: bfloat16: the cosine of every robot's z, and the largest absolute error relative to the
#: largest entry (measured: SmolLM2 cosine 0.9988-0.9995 and 1.2-1.3 %; Gemma 3 270M,
#: whose states are twice as large, cosine 0.9995 and 2.8 %, i.e. 4 bf16 steps of its
#: largest entries). float32 agrees to 1e-4.
BF16_STEP_COSINE, BF16_STEP_REL = 0.998, 0.04

#: Stated tolerance of the int8 LM (``engine.dtype=int8``) against float32: the cosine of
#: every robot's state after every layer (through the LM's final norm, z at the last) and
#: the largest absolute error relative to the largest entry, on 42 test prompts under the
#: demo's cue and rest token; the cosine per weight width (8 bits on CPUs with VNNI, 7 on
#: AVX2 alone, :func:`compass_rl.language.quantize.weight_qmax`). Measured with 8-bit
#: weights: Gemma 3 270M z 0.9945, per layer at least 0.9921, 13.9 %; SmolLM2 0.9919, 0.9919,
#: 7.8 %. With 7-bit weights: Gemma 0.9907, 0.9882, 18.0 %; SmolLM2 0.9833, 0.9620, 16.3 %.
#: In bfloat16: 0.9994 / 0.9986.
INT8_STEP_COSINE, INT8_STEP_REL = {8: 0.985, 7: 0.955}, 0.2

#: How much slower a bf16 matmul runs than float32 on a CPU without bf16 units (AVX2 AMD
#: EPYC, 2 threads, 2048x576 @ 576x1536: 58-78 ms in float32, 3.5 s in bfloat16).
EMULATED_BF16_SLOWDOWN = 50

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
#: Accepted settings; ``auto`` resolves through :func:`resolve_dtype`.
DTYPE_CHOICES = ("auto", *DTYPES)
#: The LM's int8 setting: linear layers int8, embeddings, norms and activations float32.
INT8 = "int8"
#: Accepted ``engine.dtype`` settings; ``auto`` resolves through :func:`resolve_engine_dtype`.
ENGINE_DTYPE_CHOICES = (*DTYPE_CHOICES, INT8)

_LM_GRADIENTS = contextvars.ContextVar("compass_lm_gradients", default=True)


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


#: :func:`int8_kernel`'s names: ``torch._int_mm``, and oneDNN's u8×s8 matmul on prepacked
#: weights (``torch.ops.onednn.qlinear_pointwise``).
INT_MM, ONEDNN = "torch._int_mm", "onednn"


@functools.cache
def int8_kernel() -> str | None:
    """The int8 matmul of this CPU: :data:`INT_MM` where torch dispatches ``torch._int_mm``
    to VNNI or AMX kernels, :data:`ONEDNN` on another x86 CPU with AVX2 (``torch._int_mm``
    there is a reference loop, measured 1.3 GOPS against float32's 65-82 on a Zen 3; oneDNN's
    AVX2 kernels 200-237), None elsewhere (no fast int8 matmul: ``auto`` stays float32)."""
    probe = lambda name: getattr(torch.cpu, name, lambda: False)()  # noqa: E731
    if probe("_is_vnni_supported") or probe("_is_amx_tile_supported"):
        return INT_MM
    if (probe("_is_avx2_supported") and torch.backends.mkldnn.is_available()
            and hasattr(torch.ops.onednn, "qlinear_pointwise")):
        return ONEDNN
    return None


def pack(weight_t: torch.Tensor, scale: torch.Tensor | None = None) -> tuple:
    """``weight_t`` (int8 ``[K, N]``) prepacked for oneDNN's matmul (about 1.4 ms per
    640×2048 weight), with the per-output-channel ``scale`` its kernel applies (None: 1) and
    the zero points its call takes."""
    n = weight_t.shape[1]
    return (torch.ops.onednn.qlinear_prepack(weight_t.t().contiguous(), None),
            torch.ones(n) if scale is None else scale.float().contiguous(),
            torch.zeros(n, dtype=torch.long))


def onednn_matmul(q: torch.Tensor, packed: tuple) -> torch.Tensor:
    """int8 ``q`` ``[M, K]`` by a :func:`pack`-ed weight: float32 ``[M, N]``, the integer sums
    times the packed scale."""
    weights, scale, zeros = packed
    # int8 v as uint8 v + 128 (its bits with the top one flipped), zero point 128
    unsigned = q.view(torch.uint8).bitwise_xor(128)
    return torch.ops.onednn.qlinear_pointwise(unsigned, 1.0, 128, weights, scale, zeros, None,
                                              1.0, 0, torch.float32, "none", [], "")


def int_matmul(q: torch.Tensor, weight_t: torch.Tensor) -> torch.Tensor:
    """``q @ weight_t`` (int8 ``[M, K]`` by int8 ``[K, N]``) on :func:`int8_kernel`: the
    integer sums exactly (int32 from ``torch._int_mm``; float32 from oneDNN, the weight
    packed on the fly)."""
    if int8_kernel() == ONEDNN:
        return onednn_matmul(q, pack(weight_t))
    return torch._int_mm(q, weight_t)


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


@contextlib.contextmanager
def without_lm_gradients():
    """Engines built inside the block serve steps that take no gradient through the LM
    (flights, evaluation, the live page, demo flights): ``engine.dtype=int8`` is accepted
    there, and ``auto`` is int8 on a CPU without bf16 units (:func:`resolve_engine_dtype`).
    Outside it an engine is built for training, whose gradients pass through the LM."""
    token = _LM_GRADIENTS.set(False)
    try:
        yield
    finally:
        _LM_GRADIENTS.reset(token)


def lm_gradients() -> bool:
    """Whether engines built here may need gradients through the LM (False inside
    :func:`without_lm_gradients`)."""
    return _LM_GRADIENTS.get()


def resolve_engine_dtype(name: str, device: str | torch.device = "cpu", *,
                         gradients: bool | None = None) -> tuple[str, str]:
    """The LM's precision for ``engine.dtype=name`` and why, for a use that does or does not
    take ``gradients`` through the LM (None: :func:`lm_gradients`).

    ``auto`` is bfloat16 where :func:`native_bf16`; elsewhere int8 on the CPU for a use
    without gradients where it has a fast int8 matmul
    (:func:`int8_kernel`), float32 for one with them (training). ``int8`` has no backward
    (:mod:`compass_rl.language.quantize`) and runs on the CPU only.

    Returns:
        (``float32``, ``bfloat16``, ``float16`` or ``int8``; a short reason for the log).

    Raises:
        ValueError: an unknown name; ``int8`` where gradients pass through the LM or off the
            CPU.
    """
    gradients = lm_gradients() if gradients is None else gradients
    device = torch.device(device)
    if name not in ENGINE_DTYPE_CHOICES:
        raise ValueError(f"engine.dtype={name!r} is unknown: choose one of "
                         f"{ENGINE_DTYPE_CHOICES}")
    use = "training, gradients through the LM" if gradients else "no gradient through the LM"
    if name == INT8:
        if gradients:
            raise ValueError("engine.dtype=int8 runs the frozen LM without gradients, and "
                             "training backpropagates through it (the goal tokens and ψ "
                             "learn through the LM): set engine.dtype=auto, float32 or "
                             "bfloat16 for training; int8 is for flights, evaluation and "
                             "the live page")
        if device.type != "cpu":
            raise ValueError(f"engine.dtype=int8 runs on the CPU, not on {device.type}: set "
                             "engine.dtype=auto (bfloat16 there) or engine.device=cpu")
        return INT8, f"as set; {use}"
    if name != "auto":
        resolve_dtype(name, device)  # the warning where bfloat16 is emulated
        return name, f"as set; {use}"
    if native_bf16(device):
        where = "CUDA" if device.type == "cuda" else "+".join(cpu_bf16_units())
        return "bfloat16", f"auto: bf16 units ({where}); {use}"
    if device.type == "cpu" and not gradients and int8_kernel():
        return INT8, (f"auto: this CPU ({torch.backends.cpu.get_cpu_capability()}) has no bf16 "
                      f"units, int8 on {int8_kernel()}; {use}")
    return "float32", f"auto: no bf16 units on {device.type}; {use}"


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
#: ``--dtypes`` help of the benchmarks of the frozen LM without gradients (int8 too).
LM_BENCHMARK_DTYPES_HELP = ("comma-separated engine.dtype values, the first is the baseline "
                            "(default: float32,bfloat16,int8 where the CPU has bf16 units, "
                            "else float32,int8)")


def benchmark_dtypes(*, int8: bool = False) -> str:
    """The benchmarks' default ``--dtypes``: float32 and bfloat16 where the CPU multiplies
    bf16 natively, float32 alone elsewhere (where bf16 is emulated, see
    :data:`EMULATED_BF16_SLOWDOWN`); then int8 where ``int8`` (benchmarks of the LM
    without gradients)."""
    dtypes = "float32,bfloat16" if native_bf16("cpu") else "float32"
    return f"{dtypes},{INT8}" if int8 else dtypes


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


def _linear_layers(layers) -> list:
    """The linear layers of ``layers``: anything with integer ``in_features`` and
    ``out_features`` (float or int8)."""
    return [m for m in layers.modules()
            if isinstance(getattr(m, "in_features", None), int)
            and isinstance(getattr(m, "out_features", None), int)]


def linear_shapes(layers, rows: int) -> list[tuple[int, int, int]]:
    """``(rows, in, out)`` of every linear layer in ``layers`` (float or int8: anything with
    ``in_features`` and ``out_features``), for :func:`matmul_seconds`."""
    return [(rows, m.in_features, m.out_features) for m in _linear_layers(layers)]


@contextlib.contextmanager
def linear_calls(layers):
    """Record every call of a linear layer of ``layers`` inside the block: yields
    ``{dtype: [(rows, in, out), ...]}`` (for :func:`matmuls_seconds`), the dtype being
    ``int8`` for int8 layers, autocast's inside autocast and the weight's elsewhere.

    One forward pre-hook per layer, cheap enough to leave in a timed run (unlike
    :class:`MatmulRecorder`); it sees the forward's linear layers only, and none that run
    inside compiled code (``engine.kernels``' MLPs)."""
    calls: dict[str, list] = collections.defaultdict(list)

    def record(module, args):
        if hasattr(module, "weight_int8"):
            dtype = INT8
        elif torch.is_autocast_enabled("cpu"):
            dtype = dtype_name(torch.get_autocast_dtype("cpu"))
        else:
            dtype = dtype_name(module.weight.dtype)
        calls[dtype].append((args[0].numel() // module.in_features, module.in_features,
                             module.out_features))

    hooks = [m.register_forward_pre_hook(record) for m in _linear_layers(layers)]
    try:
        yield calls
    finally:
        for hook in hooks:
            hook.remove()


#: The aten matmuls :class:`MatmulRecorder` counts: op -> index of its first operand.
_MATMUL_OPS = {torch.ops.aten.mm: 0, torch.ops.aten.addmm: 1, torch.ops.aten.bmm: 0,
               torch.ops.aten.baddbmm: 1, torch.ops.aten._int_mm: 0}


class MatmulRecorder(TorchDispatchMode):
    """Record every matmul the block runs, forward and backward, linear layers and
    attention alike (aten ``mm``, ``addmm``, ``bmm``, ``baddbmm``, ``_int_mm``):
    ``shapes`` is ``{dtype: [(rows, in, out) or (batch, rows, in, out), ...]}`` for
    :func:`matmuls_seconds`.

    A dispatch mode sees every op, which slows small ops: record a run that is not timed
    (a warm-up, the peak-memory pass). Compiled code is not seen.

    Examples:
        >>> with MatmulRecorder() as rec:
        ...     _ = torch.nn.Linear(8, 4)(torch.randn(3, 8))
        >>> dict(rec.shapes)
        {'float32': [(3, 8, 4)]}
    """

    def __init__(self):
        super().__init__()
        self.shapes: dict[str, list] = collections.defaultdict(list)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        first = _MATMUL_OPS.get(func.overloadpacket)
        if first is not None:
            a, b = args[first], args[first + 1]
            dtype = INT8 if a.dtype == torch.int8 else dtype_name(a.dtype)
            self.shapes[dtype].append((*a.shape, b.shape[-1]))
        return func(*args, **(kwargs or {}))


def matmul_seconds(shapes: list[tuple[int, ...]], dtype: str, *, repeats: int = 3) -> float:
    """Seconds this CPU takes, best of ``repeats``, for plain matmuls of ``shapes``
    (``(rows, in, out)`` each, e.g. every linear layer of one latent step, or
    ``(batch, rows, in, out)``, a batched matmul) in ``dtype`` (``float32``, ``bfloat16``,
    ``float16``, or ``int8``: int8 by int8 into int32 on
    :func:`int8_kernel`, without the activations'
    quantisation). A benchmark's achieved fraction of this CPU's matmul rate at its own
    shapes is this time over its own."""
    gen = torch.Generator().manual_seed(0)
    total = 0.0
    with torch.no_grad():
        for shape, count in collections.Counter(shapes).items():
            *batch, rows, k, n = shape
            if dtype == INT8:  # the weights prepacked where the kernel is oneDNN's
                a = torch.randint(-127, 128, (rows, k), dtype=torch.int8, generator=gen)
                b = torch.randint(-63, 64, (k, n), dtype=torch.int8, generator=gen)
                mm = (lambda a, _b, packed=pack(b): onednn_matmul(a, packed)
                      ) if int8_kernel() == ONEDNN else torch._int_mm
            else:
                mm = torch.bmm if batch else torch.mm
                a, b = (torch.randn(*batch, rows, k, generator=gen).to(DTYPES[dtype]),
                        torch.randn(*batch, k, n, generator=gen).to(DTYPES[dtype]))
            mm(a, b)  # warm
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                mm(a, b)
                best = min(best, time.perf_counter() - t0)
            total += best * count
    return total


def matmuls_seconds(shapes: dict[str, list[tuple[int, ...]]], *, repeats: int = 3) -> float:
    """:func:`matmul_seconds` summed over ``{dtype: shapes}`` (what :func:`linear_calls` and
    :class:`MatmulRecorder` record)."""
    return sum(matmul_seconds(s, dtype, repeats=repeats) for dtype, s in shapes.items())


def agreement(z: torch.Tensor, ref: torch.Tensor) -> str:
    """``"<cosine> / <error>"``: the lowest cosine of a row of ``z`` to the same row of
    ``ref`` and the largest absolute error as a share of ``ref``'s largest entry (how the
    benchmarks set a dtype's z against float32's)."""
    z, ref = z.float(), ref.float()
    cosine = torch.nn.functional.cosine_similarity(z, ref, dim=-1).min()
    return f"{cosine:.4f} / {(z - ref).abs().max() / ref.abs().max():.1%}"


def timed(fn, totals: dict, name: str, *, shapes: list | None = None):
    """``fn`` that adds its wall time to ``totals[name]``; given ``shapes``, it also appends
    each call's argument shapes there (``None`` for an argument that is not a tensor): how
    a benchmark learns the rows a timed step ran at."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if shapes is not None:
            shapes.append(tuple(getattr(a, "shape", None) for a in args))
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] = totals.get(name, 0.0) + time.perf_counter() - t0
    return wrapper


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
