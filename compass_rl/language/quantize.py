"""int8 linear layers for the frozen LM's steps that take no gradient through it.

``engine.dtype=int8`` replaces every linear layer of the LM's decoder layers (attention
projections and MLPs) by an :class:`Int8Linear`; the embeddings, the norms, the attention
itself and the language head (tied to the embeddings) stay float32, and so do the
activations between layers. A layer multiplies int8 by int8 into int32
(:func:`compass_rl.precision.int8_kernel`: ``torch._int_mm`` where the CPU has VNNI or AMX,
oneDNN's u8×s8 matmul on an AVX2 CPU without them, where ``torch._int_mm`` runs a reference
loop about 50 times slower than float32):

* weights: symmetric int8 per output channel, quantised once (7-bit, ±63, on a CPU whose
  int8 matmul saturates beyond that: AVX2 without VNNI, :func:`weight_qmax`);
* activations: quantised dynamically, symmetric int8 per token row, with the layer's
  :data:`OUTLIER_CHANNELS` outlier input channels in a second group with its own per-row
  scale (a second, small int8 matmul). A few channels of an LM's hidden states run 10-40
  times the row's root mean square; sharing one scale with them costs every other channel
  most of its bits (Gemma 3 270M: z's cosine to float32 0.985 with one group, 0.995 with the
  outliers apart). The outlier channels are fixed per layer when the LM is quantised: the
  largest per-channel magnitudes of its inputs over a calibration text
  (:data:`CALIBRATION_TEXTS` in the engine's wrapper, :func:`quantise_linears`).

Every token row is quantised on its own, so a robot's reasoning state does not depend on
which other robots share its batch, and the cached step equals a full forward of the
program (to float rounding, and the odd activation one int8 step off where float rounding
tips a value across a step). The error stays near that of the int8 weights alone
(:data:`~compass_rl.precision.INT8_STEP_COSINE`). There is no backward: a use that needs a
gradient through the LM (training's goal tokens and ψ) is refused the setting before the LM
is built (:func:`compass_rl.precision.resolve_engine_dtype`).

``torch.ao.quantization.quantize_dynamic`` was measured and left out: its activation scale is
one per tensor, so one token's outlier coarsens every token of the batch (Gemma 3 270M: z's
cosine to float32 0.46-0.51).

Examples:
    >>> layer = Int8Linear.from_linear(nn.Linear(64, 32), torch.arange(16))
    >>> with torch.no_grad():
    ...     layer(torch.randn(5, 64)).shape
    torch.Size([5, 32])
"""

from __future__ import annotations

import functools

import torch
from torch import nn

from compass_rl import precision
from compass_rl.precision import ONEDNN, int_matmul, onednn_matmul, pack

#: Input channels per layer quantised apart from the rest (their own per-row scale).
OUTLIER_CHANNELS = 16
#: Commands whose wrapped prompts calibrate the outlier channels.
CALIBRATION_TEXTS = ("go east", "the opposite of south", "hold your position")
#: Leading calibration tokens left out (a first token's state can be huge, e.g. Gemma's BOS).
CALIBRATION_SKIP = 1
#: The int8 range of activations, and of weights where the CPU's int8 matmul is exact over
#: it (symmetric: -127 … 127).
QMAX = 127.0
#: The weights' range where it is not: AVX2 without VNNI multiplies int8 pairs into int16
#: sums that saturate unless the second operand stays within ±64 (:func:`weight_qmax`).
QMAX_SATURATING = 63.0
#: Smallest scale (an all-zero row or channel).
_TINY = 1e-12


@functools.cache
def weight_qmax() -> float:
    """:data:`QMAX` where :func:`int_matmul` on this CPU is exact over the whole int8 range
    (VNNI, AVX512-VNNI, AMX), else :data:`QMAX_SATURATING` (AVX2 alone: its int16 pair sums
    saturate, e.g. 11-22 % of the largest entry off on random full-range operands). Probed
    once, on the worst case."""
    a = torch.full((17, 64), 127, dtype=torch.int8)
    b = torch.full((64, 8), 127, dtype=torch.int8)
    exact = bool((int_matmul(a, b) == 127 * 127 * 64).all())
    return QMAX if exact else QMAX_SATURATING


def _quantise_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``x`` ``[M, K]`` float -> int8 ``[M, K]`` and the per-row scale ``[M, 1]``."""
    scale = x.abs().amax(-1, keepdim=True).clamp_min(_TINY) / QMAX
    return torch.round(x / scale).to(torch.int8), scale


def int8_linear(x: torch.Tensor, weight: torch.Tensor, scale: torch.Tensor,
                bias: torch.Tensor | None, channels: torch.Tensor,
                packed: tuple | None = None) -> torch.Tensor:
    """``x @ W.T + b`` with W = ``weight.T * scale`` (int8 ``[K, N]``, float ``[N]``), the
    activations quantised per token row, input ``channels`` (``[k]``, may be empty) as a
    group of their own; ``packed``: oneDNN's packing of ``weight`` and of its ``channels``
    rows, each with ``scale`` (:func:`pack`; None: :func:`int_matmul`).

    Returns float32 ``[*, N]``.
    """
    lead, width = x.shape[:-1], x.shape[-1]
    flat = x.reshape(-1, width).float()
    apart = channels.numel() > 0
    if apart:
        outliers = flat.index_select(1, channels)
        flat = flat.index_fill(1, channels, 0.0)
    q, row_scale = _quantise_rows(flat)
    if apart:
        q_out, out_scale = _quantise_rows(outliers)
    if packed is None:  # torch._int_mm's int32 sums, scaled after
        out = int_matmul(q, weight) * row_scale
        if apart:
            out = out + int_matmul(q_out, weight.index_select(0, channels)) * out_scale
        out = out * scale
    else:  # oneDNN applies the weight scale in its kernel; the row scales in place
        out = onednn_matmul(q, packed[0]).mul_(row_scale)
        if apart:
            out.addcmul_(onednn_matmul(q_out, packed[1]), out_scale)
    if bias is not None:
        out = out + bias
    return out.reshape(*lead, -1)


class Int8Linear(nn.Module):
    """A frozen linear layer in int8 (:func:`int8_linear`); no gradient passes through it.

    Attributes:
        weight_int8: ``[in_features, out_features]`` int8 (the layout ``torch._int_mm`` reads).
        weight_scale: ``[out_features]`` float32, per output channel.
        bias: ``[out_features]`` float32, or None.
        channels: ``[k]`` the outlier input channels, quantised apart.
        packed: where :func:`~compass_rl.precision.int8_kernel` is oneDNN, the weights
            prepacked for it (opaque tensors, neither buffers nor copied:
            :meth:`__getstate__` leaves them out and the next call packs them again), else
            None.
    """

    def __init__(self, weight_int8: torch.Tensor, weight_scale: torch.Tensor,
                 bias: torch.Tensor | None, channels: torch.Tensor):
        super().__init__()
        self.in_features, self.out_features = weight_int8.shape
        self.register_buffer("weight_int8", weight_int8)
        self.register_buffer("weight_scale", weight_scale)
        self.register_buffer("bias", bias)
        self.register_buffer("channels", channels.to(device=weight_int8.device,
                                                     dtype=torch.long))
        self.packed = None

    def _packed(self) -> tuple | None:
        if precision.int8_kernel() == ONEDNN and self.packed is None:
            apart = (pack(self.weight_int8.index_select(0, self.channels), self.weight_scale)
                     if self.channels.numel() else None)
            self.packed = (pack(self.weight_int8, self.weight_scale), apart)
        return self.packed

    def __getstate__(self):
        return {**super().__getstate__(), "packed": None}

    @classmethod
    def from_linear(cls, linear: nn.Linear, channels: torch.Tensor) -> "Int8Linear":
        """``linear``'s weights quantised symmetrically per output channel, ``channels``
        its outlier inputs."""
        w = linear.weight.detach().float()
        scale = w.abs().amax(1).clamp_min(_TINY) / weight_qmax()
        q = torch.round(w / scale[:, None]).to(torch.int8)
        bias = None if linear.bias is None else linear.bias.detach().float().clone()
        return cls(q.t().contiguous(), scale, bias, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            raise RuntimeError("engine.dtype=int8 runs the frozen LM without gradients, and "
                               "this step backpropagates through it: set engine.dtype=auto, "
                               "float32 or bfloat16")
        return int8_linear(x, self.weight_int8, self.weight_scale, self.bias, self.channels,
                           self._packed())

    def extra_repr(self) -> str:
        return (f"in_features={self.in_features}, out_features={self.out_features}, "
                f"bias={self.bias is not None}, outlier_channels={self.channels.numel()}")


@torch.no_grad()
def layer_states(decoder: nn.Module, run) -> list[torch.Tensor]:
    """The last token's state after each of ``decoder``'s layers, through its final norm (on
    z's scale), while ``run()`` runs: per layer ``[rows, d_LM]`` float32, one entry per
    layer the run passes through. How int8 is measured against float32 layer by layer."""
    states: list[torch.Tensor] = []

    def record(_module, _args, output):
        hidden = output[0] if isinstance(output, tuple) else output
        states.append(hidden[:, -1].detach().float())

    hooks = [layer.register_forward_hook(record) for layer in decoder.layers]
    try:
        run()
    finally:
        for hook in hooks:
            hook.remove()
    return [decoder.norm(s).float() for s in states]


@torch.no_grad()
def input_magnitudes(decoder: nn.Module,
                     calibration: list[list[int]]) -> dict[nn.Linear, torch.Tensor]:
    """Per linear layer of ``decoder.layers``, the largest magnitude of each input channel
    over the ``calibration`` token-id lists run through ``decoder`` (their first
    :data:`CALIBRATION_SKIP` tokens left out)."""
    peaks: dict[nn.Linear, torch.Tensor] = {}

    def record(module, args, _output):
        x = args[0].detach().float()[:, CALIBRATION_SKIP:]
        peak = x.reshape(-1, x.shape[-1]).abs().amax(0)
        peaks[module] = peak if module not in peaks else torch.maximum(peaks[module], peak)

    hooks = [m.register_forward_hook(record) for m in decoder.layers.modules()
             if isinstance(m, nn.Linear)]
    device = decoder.get_input_embeddings().weight.device
    try:
        for ids in calibration:
            decoder(input_ids=torch.tensor([ids], device=device), use_cache=False)
    finally:
        for hook in hooks:
            hook.remove()
    return peaks


def quantise_linears(decoder: nn.Module, calibration: list[list[int]]) -> int:
    """Replace every ``nn.Linear`` of ``decoder.layers`` (the LM's decoder layers) by an
    :class:`Int8Linear`, in place, freeing the float weights; each layer's outlier channels
    are the :data:`OUTLIER_CHANNELS` largest of :func:`input_magnitudes` over
    ``calibration`` (token-id lists longer than :data:`CALIBRATION_SKIP`). Returns how many.

    Raises:
        ValueError: no calibration tokens.
    """
    if not any(len(ids) > CALIBRATION_SKIP for ids in calibration):
        raise ValueError(f"int8 calibration needs a token list longer than {CALIBRATION_SKIP}")
    peaks = input_magnitudes(decoder, calibration)
    count = 0
    for module in list(decoder.layers.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, nn.Linear):
                k = min(OUTLIER_CHANNELS, child.in_features)
                peak = peaks.get(child, torch.zeros(child.in_features, device=child.weight.device))
                channels = peak.topk(k).indices.sort().values
                setattr(module, name, Int8Linear.from_linear(child, channels))
                count += 1
    return count
