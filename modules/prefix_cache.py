"""Stored keys and values of programs: a fixed pool of slots with LRU eviction.

Every program P ‖ T runs once through the first ℓ layers and its keys and values are kept
in a slot of a pool (per layer ``[S, kv_heads, T, head_dim]``, left-padded to the longest
program). Without a budget every program has its own slot, encoded up front. With a byte
budget the pool holds as many slots as fit; programs are encoded when a reasoning step first
reads them and the least recently read ones give their slots up, so the paper's corpus
(thousands of prompts × 64 traces of ~220 tokens) runs in a bounded memory.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from tqdm.auto import tqdm

from compass_rl.log import get_logger

log = get_logger(__name__)


@dataclass
class PrefixCache:
    """Keys and values of distinct programs after the first ℓ layers (left-padded), in the
    engine's dtype.

    Attributes:
        keys: per layer ``[U, kv_heads, T, head_dim]``.
        values: per layer, as ``keys``.
        mask: ``[U, T]`` 1 on real tokens, 0 on left padding.
        lengths: ``[U]`` real tokens per program.
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    mask: torch.Tensor
    lengths: torch.Tensor

    def __len__(self) -> int:
        return int(self.lengths.numel())

    @property
    def nbytes(self) -> int:
        """Memory held by the stored keys and values."""
        return sum(t.numel() * t.element_size() for t in (*self.keys, *self.values))

    def row(self, i: int) -> "PrefixCache":
        """Program ``i`` alone (a view)."""
        return PrefixCache(keys=[k[i:i + 1] for k in self.keys],
                           values=[v[i:i + 1] for v in self.values],
                           mask=self.mask[i:i + 1], lengths=self.lengths[i:i + 1])

    @staticmethod
    def stack(parts: list["PrefixCache"]) -> "PrefixCache":
        """Programs of several caches in one, left-padded to common widths per layer."""
        def cat(tensors: list[torch.Tensor], dim: int) -> torch.Tensor:
            width = max(t.shape[dim] for t in tensors)
            padded = []
            for t in tensors:
                shape = list(t.shape)
                shape[dim] = width - t.shape[dim]
                padded.append(torch.cat([t.new_zeros(shape), t], dim=dim))
            return torch.cat(padded)

        layers = range(len(parts[0].keys))
        return PrefixCache(keys=[cat([p.keys[l] for p in parts], -2) for l in layers],
                           values=[cat([p.values[l] for p in parts], -2) for l in layers],
                           mask=cat([p.mask for p in parts], -1),
                           lengths=torch.cat([p.lengths for p in parts]))


@dataclass(frozen=True)
class MemoryPlan:
    """What storing every program would cost, against the budget.

    Attributes:
        programs: distinct programs.
        tokens: the longest program (every slot is that wide).
        layers: layers whose keys and values are stored (ℓ).
        slot_bytes: bytes of one slot's program (keys and values of every layer).
        rest_bytes: bytes of the held feedback token kept beside each slot's program (one
            token per layer, :meth:`LMReasoner.step_at_rest`).
        budget_bytes: the byte budget (None: no bound); it holds a slot and its rest token.
    """

    programs: int
    tokens: int
    layers: int
    slot_bytes: int
    rest_bytes: int
    budget_bytes: int | None

    @property
    def held_bytes(self) -> int:
        """Bytes one slot holds: its program and the kept rest token."""
        return self.slot_bytes + self.rest_bytes

    @property
    def slots(self) -> int:
        """Slots in the pool: one per program, or as many as the budget holds."""
        if self.budget_bytes is None:
            return self.programs
        return min(self.programs, self.budget_bytes // self.held_bytes)

    @property
    def all_bytes(self) -> int:
        return self.programs * self.held_bytes

    def describe(self) -> str:
        gb = 1e9
        budget = "no budget" if self.budget_bytes is None else f"budget {self.budget_bytes / gb:.2f} GB"
        return (f"prefix cache: {self.programs} programs x ({self.tokens} tokens + 1 rest token) "
                f"x {self.layers} layers x {self.slot_bytes / self.tokens / self.layers / 1e3:.2f} "
                f"kB K/V per token and layer = {self.all_bytes / gb:.2f} GB for all; {budget}: "
                f"{self.slots} slots ({self.slots * self.held_bytes / gb:.2f} GB)")


def device_memory(device: torch.device) -> int:
    """Total memory of ``device`` in bytes (physical RAM for the CPU)."""
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


class ProgramCache:
    """Slots of stored programs, filled on demand and evicted least recently read first.

    Args:
        programs: token ids of every distinct program (the cache's program ids are their
            positions).
        encode: runs a list of programs through the first ℓ layers -> :class:`PrefixCache`.
        budget_bytes: bound on the pool's keys and values; None: one slot per program,
            every program encoded now.
        chunk: programs encoded per call of ``encode``.
        progress: a progress bar while the programs are encoded up front.
        store: without a budget, a file that keeps the encoded pool: read back when it holds
            this layout (its name must say which engine, precision and programs wrote it:
            :meth:`LMReasoner.set_programs`), else written once encoded (atomically). None:
            encoded here every time.
    """

    def __init__(self, programs: list[list[int]], encode: Callable[[list[list[int]]], PrefixCache],
                 *, budget_bytes: int | None = None, chunk: int = 16, progress: bool = False,
                 store: Path | None = None):
        if not programs:
            raise ValueError("no programs given: pass one token-id list per distinct program")
        if budget_bytes is not None and budget_bytes <= 0:
            raise ValueError(f"budget_bytes={budget_bytes} is invalid: give a positive byte "
                             "budget, or None for no bound")
        self.programs, self._encode, self.chunk = programs, encode, chunk
        self.width = max(len(p) for p in programs)
        longest = max(range(len(programs)), key=lambda i: len(programs[i]))
        probe = encode([programs[longest]])  # the layout of one slot, per layer
        slot_bytes = probe.nbytes
        rest_bytes = sum(t.nbytes // t.shape[-2] for t in (*probe.keys, *probe.values))
        self.plan = MemoryPlan(programs=len(programs), tokens=self.width,
                               layers=len(probe.keys), slot_bytes=slot_bytes,
                               rest_bytes=rest_bytes, budget_bytes=budget_bytes)
        slots = self.plan.slots
        room = device_memory(probe.mask.device)
        if budget_bytes is None and self.plan.all_bytes > room:
            raise ValueError(f"storing every program needs {self.plan.all_bytes / 1e9:.1f} GB, "
                             f"more than the {room / 1e9:.1f} GB of {probe.mask.device}: set "
                             "traces.cache_gb to bound it")
        if slots < 1:
            raise ValueError(f"the prefix cache budget ({budget_bytes / 1e9:.3f} GB) holds no "
                             f"program: one needs {self.plan.held_bytes / 1e9:.3f} GB; raise the "
                             "budget")
        self.pool = PrefixCache(
            keys=[k.new_zeros(slots, *k.shape[1:]) for k in probe.keys],
            values=[v.new_zeros(slots, *v.shape[1:]) for v in probe.values],
            mask=probe.mask.new_zeros(slots, self.width),
            lengths=probe.lengths.new_zeros(slots))
        #: program id -> slot, least recently read first
        self._slot_of: OrderedDict[int, int] = OrderedDict()
        self._free = list(range(slots))[::-1]  # slot 0 is taken first
        #: programs encoded so far (a program evicted and read again counts twice)
        self.encoded = 0
        self._slot_table = torch.full((len(programs),), -1, dtype=torch.long,
                                      device=probe.mask.device)
        #: per layer ``[slots, kv_heads, 1, head_dim]``: keys and values of a held feedback
        #: token after each slot's program (:meth:`LMReasoner.step_at_rest`), valid where
        #: :attr:`rest_ready`; None until first kept
        self.rest_keys: list[torch.Tensor] | None = None
        self.rest_values: list[torch.Tensor] | None = None
        self.rest_ready = torch.zeros(slots, dtype=torch.bool, device=probe.mask.device)
        if budget_bytes is None:  # program p in slot p (free slots are taken from 0 up)
            if store is None or not self._read(Path(store)):
                self._load(torch.arange(len(programs), device=probe.mask.device),
                           progress=progress)
                if store is not None:
                    self._write(Path(store))

    def __len__(self) -> int:
        return len(self.programs)

    def _read(self, path: Path) -> bool:
        """Take every program's slot from ``path`` when it holds this pool's layout (True);
        a missing, unreadable or other file is left to be encoded and written again."""
        if not path.is_file():
            return False
        try:
            saved = torch.load(path, map_location=self.pool.mask.device, weights_only=True,
                               mmap=True)
            pool = PrefixCache(keys=list(saved["keys"]), values=list(saved["values"]),
                               mask=saved["mask"], lengths=saved["lengths"])
        except Exception as err:  # noqa: BLE001 - any unreadable file is encoded again
            log.warning(f"prefix cache {path} is unreadable ({type(err).__name__}): encoding "
                        "the programs again")
            return False
        layout = lambda c: [(t.shape, t.dtype) for t in (*c.keys, *c.values, c.mask, c.lengths)]  # noqa: E731
        if layout(pool) != layout(self.pool):
            log.warning(f"prefix cache {path} holds another layout: encoding the programs again")
            return False
        self.pool = pool
        for p in range(len(self.programs)):
            self._slot_of[p] = self._free.pop()
        self._slot_table.copy_(torch.arange(len(self.programs)))
        log.info(f"prefix cache: {len(self.programs)} programs read from {path}")
        return True

    def _write(self, path: Path) -> None:
        """Keep the encoded pool in ``path`` (written to a temporary file, then renamed)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        p = self.pool
        torch.save({"keys": p.keys, "values": p.values, "mask": p.mask, "lengths": p.lengths}, tmp)
        os.replace(tmp, path)

    @property
    def resident(self) -> int:
        """Programs that hold a slot now."""
        return len(self._slot_of)

    def slots(self, index: torch.Tensor) -> torch.Tensor:
        """Slots of programs ``index`` ``[R]`` (encoding the missing ones); the pool is then
        :attr:`pool`."""
        if self.plan.budget_bytes is None:  # every program holds its own slot: slot p is p
            return index
        return self._load(index)

    def forget_rest(self) -> None:
        """Drop the kept keys and values of the held feedback token (it changed)."""
        self.rest_ready.zero_()

    def keep_rest(self, slots: torch.Tensor, keys: list[torch.Tensor],
                  values: list[torch.Tensor]) -> None:
        """Keep the held feedback token's keys and values ``[len(slots), kv, 1, D]`` per
        layer after the programs in ``slots``."""
        if self.rest_keys is None:
            self.rest_keys = [k.new_zeros(self.plan.slots, *k.shape[1:]) for k in keys]
            self.rest_values = [v.new_zeros(self.plan.slots, *v.shape[1:]) for v in values]
        for store, new in ((self.rest_keys, keys), (self.rest_values, values)):
            for layer, t in enumerate(new):
                store[layer][slots] = t
        self.rest_ready[slots] = True

    def extended(self, programs: list[list[int]]) -> "ProgramCache":
        """A cache of ``programs`` (every one resident, no budget) that copies the keys and
        values of the programs this cache holds and encodes only the others: how a policy
        in flight takes the programs of a new command."""
        stored = {tuple(q): i for i, q in enumerate(self.programs)}

        def encode(batch: list[list[int]]) -> PrefixCache:
            fresh = [q for q in batch if tuple(q) not in stored]
            encoded, j, rows = (self._encode(fresh) if fresh else None), 0, []
            for q in batch:
                if tuple(q) in stored:
                    slot = int(self.slots(torch.tensor([stored[tuple(q)]]))[0])
                    rows.append(self.pool.row(slot))
                else:
                    rows.append(encoded.row(j))
                    j += 1
            return PrefixCache.stack(rows)

        return ProgramCache(programs, encode, chunk=self.chunk)

    def _load(self, index: torch.Tensor, progress: bool = False) -> torch.Tensor:
        wanted = torch.unique(index).tolist()
        if len(wanted) > len(self._free) + len(self._slot_of):
            raise ValueError(f"one reasoning step reads {len(wanted)} distinct programs but the "
                             f"prefix cache budget holds {self.plan.slots}: raise the budget "
                             "(traces.cache_gb) or fly fewer programs at once")
        keep = set(wanted)
        missing = [p for p in wanted if p not in self._slot_of]
        for p in wanted:
            if p in self._slot_of:
                self._slot_of.move_to_end(p)
        while len(self._free) < len(missing):
            victim = next(p for p in self._slot_of if p not in keep)
            self._free.append(self._slot_of.pop(victim))
            self._slot_table[victim] = -1
        starts = range(0, len(missing), self.chunk)
        for start in tqdm(starts, desc="prefix encoding", unit="chunk", disable=not progress):
            self._store(missing[start:start + self.chunk])
        return self._slot_table[index.to(self._slot_table.device)]

    @torch.no_grad()
    def _store(self, ids: list[int]) -> None:
        enc = self._encode([self.programs[p] for p in ids])
        for row, p in enumerate(ids):
            slot = self._free.pop()
            for pool, new in ((self.pool.keys, enc.keys), (self.pool.values, enc.values)):
                for layer, t in enumerate(new):
                    w = t.shape[-2]  # the chunk's width (a sliding-window layer may keep less)
                    pool[layer][slot].zero_()
                    pool[layer][slot, :, pool[layer].shape[-2] - w:] = t[row]
            self.pool.mask[slot].zero_()
            self.pool.mask[slot, self.width - enc.mask.shape[-1]:] = enc.mask[row]
            self.pool.lengths[slot] = enc.lengths[row]
            self.rest_ready[slot] = False
            self._slot_of[p] = slot
            self._slot_table[p] = slot
        self.encoded += len(ids)
