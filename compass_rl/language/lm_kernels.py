"""Compiled RMSNorms and gated MLPs for the frozen LM's latent step on the CPU.

A reasoning step of 1024 robots runs 2048 token rows through the LM; on two CPU cores its
elementwise passes (the RMSNorm's upcast, square, mean, rsqrt and products; the MLP's
activation and product) cost about as much as its bf16 matmuls. ``torch.compile`` fuses
each block's passes into one loop, with float32 inside the fused loop where the eager
forward rounds to bf16 between ops. Compiled and eager agree to bf16 rounding, and the
compiled step lies closer to the float32 step (``benchmarks/closed_loop.py``).

:func:`install` wraps the LM's known RMSNorms and gated MLPs (matched by class name, so
an LM whose blocks differ keeps transformers' forwards), and the int8 linear layers of an
``engine.dtype=int8`` LM (:mod:`compass_rl.language.quantize`; inside a gated MLP they
compile with it, their activations' quantisation fused with the MLP's elementwise passes).
A wrapped module runs its compiled form only inside :func:`active` (what :meth:`LMReasoner.step
<compass_rl.modules.LMReasoner.step>` opens for steps of at least :data:`MIN_ROWS`
token rows), without gradients; everywhere else (prefix encoding, full forwards,
generation, training through the LM) it runs transformers' own forward. Each block compiles
for the first shape it meets with static sizes, a few seconds, and once more, with the sizes
that changed made symbolic, at the first other shape (dynamo's automatic dynamic shapes), so
a run over many fleet sizes stays compiled within dynamo's recompile limit; should
compilation fail (no C++ compiler), the blocks fall back to eager with one warning.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import logging
import types

import torch
import torch.nn.functional as F
from torch import nn

from compass_rl import precision
from compass_rl.language import quantize

#: Latent steps with fewer token rows run eager: there compilation does not pay.
MIN_ROWS = 512
#: RMSNorms computing ``weight * norm(x.float()).to(dtype)``.
WEIGHT_AFTER_CAST = {"LlamaRMSNorm", "Qwen2RMSNorm", "Qwen3RMSNorm", "MistralRMSNorm"}
#: RMSNorms computing ``(norm(x.float()) * (1 + weight)).to(dtype)``.
ONE_PLUS_WEIGHT = {"GemmaRMSNorm", "Gemma2RMSNorm", "Gemma3RMSNorm"}
#: MLPs computing ``down(act(gate(x)) * up(x))``.
GATED_MLPS = {"LlamaMLP", "Qwen2MLP", "Qwen3MLP", "MistralMLP", "GemmaMLP", "Gemma2MLP",
              "Gemma3MLP"}
_MLP_PROJECTIONS = ("gate_proj", "up_proj", "down_proj")
#: The activations of those MLPs (``hidden_act`` / ``hidden_activation``).
ACTIVATIONS = {"silu": F.silu,
               "gelu_pytorch_tanh": functools.partial(F.gelu, approximate="tanh")}

_ACTIVE = contextvars.ContextVar("compass_compiled_kernels", default=False)
_log = logging.getLogger(__name__)
_failed: list[str] = []


@contextlib.contextmanager
def active(enabled: bool = True):
    """Run wrapped modules compiled inside the block (without gradients)."""
    token = _ACTIVE.set(enabled)
    try:
        yield
    finally:
        _ACTIVE.reset(token)


def _rms(x, eps: float):
    """``x`` in float32 over its root mean square (the normalisation both styles share)."""
    h = x.float()
    return h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + eps)


def _norm_weight_after_cast(x, weight, eps: float):
    return weight * _rms(x, eps).to(x.dtype)


def _norm_one_plus_weight(x, weight, eps: float):
    return (_rms(x, eps) * (1.0 + weight.float())).type_as(x)


def _project(x, projection):
    """``x`` through a projection: a float weight, or an int8 layer's (weight, scale, bias,
    outlier channels)."""
    if isinstance(projection, tuple):
        return quantize.int8_linear(x, *projection)
    return F.linear(x, projection)


def _gated_mlp(x, gate, up, down, act: str):
    return _project(ACTIVATIONS[act](_project(x, gate)) * _project(x, up), down)


def _int8(module: quantize.Int8Linear) -> tuple:
    return module.weight_int8, module.weight_scale, module.bias, module.channels


def _int8_compiles() -> bool:
    """Whether int8 layers go through the compiler: not on oneDNN's kernel, whose prepacked
    weights are opaque to it (the layers run eager, :meth:`Int8Linear.forward`)."""
    return precision.int8_kernel() != precision.ONEDNN


def _projection(module: nn.Module):
    """What :func:`_project` takes for ``module`` (None: neither kind of layer, or an int8
    layer that runs eager)."""
    if isinstance(module, quantize.Int8Linear):
        return _int8(module) if _int8_compiles() else None
    if isinstance(module, nn.Linear) and module.bias is None:
        return module.weight
    return None


@functools.cache
def _compiled(fn):
    # dynamic=None: static kernels for the first shape, symbolic sizes after a change
    return torch.compile(fn, dynamic=None)


def _wrap(module: nn.Module, fn, inputs) -> None:
    """Route ``module.forward`` to ``_compiled(fn)(x, *inputs(module))`` inside
    :func:`active`."""
    eager = module.forward

    def forward(self, x, *args, **kwargs):
        if args or kwargs or not _ACTIVE.get() or _failed or torch.is_grad_enabled():
            return eager(x, *args, **kwargs)
        try:
            return _compiled(fn)(x, *inputs(self))
        except Exception as error:  # noqa: BLE001 - a compiler failure: run eager instead
            out = eager(x)  # an error of the inputs themselves is raised here, as eager would
            _failed.append(repr(error))
            reason = (str(error).splitlines() or [type(error).__name__])[0]
            _log.warning("compiled LM kernels are off (%s): the latent step runs eager; set "
                         "engine.kernels=eager to skip the attempt", reason)
            return out

    module.forward = types.MethodType(forward, module)


def install(model: nn.Module) -> dict[str, int]:
    """Wrap ``model``'s known RMSNorms, gated MLPs and int8 linear layers outside them
    (:mod:`compass_rl.language.quantize`); returns how many of each."""
    counts = {"rms_norm": 0, "gated_mlp": 0, "int8_linear": 0}
    in_mlps: set[int] = set()
    for module in model.modules():
        name, act = type(module).__name__, _activation(module)
        if name in WEIGHT_AFTER_CAST and hasattr(module, "variance_epsilon"):
            _wrap(module, _norm_weight_after_cast, lambda m: (m.weight, m.variance_epsilon))
            counts["rms_norm"] += 1
        elif name in ONE_PLUS_WEIGHT and hasattr(module, "eps"):
            _wrap(module, _norm_one_plus_weight, lambda m: (m.weight, m.eps))
            counts["rms_norm"] += 1
        elif name in GATED_MLPS and act in ACTIVATIONS and all(
                _projection(getattr(module, p)) is not None for p in _MLP_PROJECTIONS):
            _wrap(module, _gated_mlp, lambda m, act=act: (
                *(_projection(getattr(m, p)) for p in _MLP_PROJECTIONS), act))
            in_mlps.update(id(getattr(module, p)) for p in _MLP_PROJECTIONS)
            counts["gated_mlp"] += 1
    for module in model.modules():
        if (isinstance(module, quantize.Int8Linear) and id(module) not in in_mlps
                and _int8_compiles()):
            _wrap(module, quantize.int8_linear, _int8)
            counts["int8_linear"] += 1
    return counts


def _activation(mlp: nn.Module) -> str | None:
    config = getattr(mlp, "config", None)
    return getattr(config, "hidden_act", None) or getattr(config, "hidden_activation", None)
