"""Peak tensor memory of a block of code, measured in-process on any device.

:class:`PeakTensorMemory` is a ``TorchDispatchMode`` that counts the storage of every
tensor an operator returns until the last tensor viewing it is freed, so the peak of live
bytes is the peak memory the block's tensors held (weights and inputs allocated before
the block are not counted). It works on CPU, where torch has no allocator statistics.

Examples:
    >>> with PeakTensorMemory() as mem:
    ...     y = torch.ones(1024, 1024) * 2
    >>> round(mem.peak_mib)
    8
"""

from __future__ import annotations

import weakref

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten


class PeakTensorMemory(TorchDispatchMode):
    """Track live and peak bytes of the tensors created inside the block."""

    def __init__(self):
        super().__init__()
        self.live = 0
        self.peak = 0
        self._refs: dict[int, list] = {}  # storage pointer -> [bytes, live tensors]

    def _release(self, ptr: int) -> None:
        entry = self._refs.get(ptr)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            self.live -= entry[0]
            del self._refs[ptr]

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        # Views of tensors made before the block (weights, inputs) hold no new memory.
        inputs = {a.untyped_storage().data_ptr() for a in tree_flatten((args, kwargs))[0]
                  if isinstance(a, torch.Tensor) and a.device.type != "meta"}
        for t in tree_flatten(out)[0]:
            if not isinstance(t, torch.Tensor) or t.device.type == "meta":
                continue
            storage = t.untyped_storage()
            ptr = storage.data_ptr()
            if ptr == 0:
                continue
            entry = self._refs.get(ptr)
            if entry is None and ptr in inputs:
                continue
            if entry is None:
                entry = self._refs[ptr] = [storage.nbytes(), 0]
                self.live += entry[0]
                self.peak = max(self.peak, self.live)
            entry[1] += 1
            weakref.finalize(t, self._release, ptr)
        return out

    @property
    def peak_mib(self) -> float:
        return self.peak / 2 ** 20
