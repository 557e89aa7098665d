"""LMReasoner: the latent reasoning update z_i = φ_{1:ℓ}(P_i ‖ T_i ‖ f_i ‖ g).

The prefix P ‖ T (wrapped prompt and thinking trace) runs once through the first ℓ layers
and its keys and values are kept (:class:`PrefixCache`, one entry per distinct program,
shared by every robot that reads it). At every reasoning step only the loop tokens run, as
input embeddings: f and g (the paper), or f, ``goal_tokens - 1`` further learned tokens and g
(a variant with more learned positions between the program and the state that is read);
their attention reads the stored tensors, which are never modified
(:mod:`compass_rl.language.prefix_attention`). Because of causal masking no language token
attends to a loop token, so the cached step equals a full forward of the whole program.
With f held at rest, f's keys and values depend on the program alone; they are kept beside
it and only the goal tokens run (:meth:`LMReasoner.step_at_rest`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from transformers import DynamicCache

from compass_rl.language.engines import Engine
from compass_rl.keys import FEEDBACK, PROGRAM_INDEX, Z
from compass_rl.language import lm_kernels
from compass_rl.modules import goal_depth
from compass_rl.language.prefix_attention import PrefixGroups
from compass_rl.modules.prefix_cache import PrefixCache, ProgramCache

#: f and g: the paper's loop tokens (``goal_tokens=1``).
LOOP_TOKENS = 2
#: programs per pass when the keys and values of f at rest are computed to keep
REST_CHUNK = 64


def unique_programs(programs: list[list[int]]) -> tuple[list[list[int]], torch.Tensor]:
    """Distinct programs and, per input, the index of its distinct program.

    Examples:
        >>> unique_programs([[1, 2], [3], [1, 2]])
        ([[1, 2], [3]], tensor([0, 1, 0]))
    """
    seen: dict[tuple[int, ...], int] = {}
    index = [seen.setdefault(tuple(p), len(seen)) for p in programs]
    return [list(p) for p in seen], torch.tensor(index, dtype=torch.long)


class LMReasoner(TensorDictModuleBase):
    """Maps each robot's program and feedback token to its reasoning state ``z``.

    The LM stays frozen and outside this module's parameters (checkpoints hold only the
    goal token and the standardisation statistics); gradients reach ``goal`` and, through
    the ``feedback`` input, the adapter ψ and the backbone.

    Reads ``("agents", "feedback")`` ``[*, d_LM]`` and ``("agents", "program_index")``
    ``[*]`` (row of :attr:`prefix`); writes ``("agents", "z")`` ``[*, d_LM]``, standardised
    per dimension with the statistics set by :meth:`calibrate` (identity until then).

    Args:
        engine: the reasoning engine (its ``ell`` is the extraction depth).
        seed: initialisation seed of the goal token.
        chunk_size: programs encoded per batch when the prefix cache is built.
        goal_tokens: learned tokens after f; z is read at the last, g (1: the paper's single
            goal token). Each one adds a token to every reasoning step's LM pass.
        goal_init: ``[d_LM]`` where g starts (e.g. a token's embedding); None: a random
            direction drawn from ``seed`` at the scale of the LM's tokens.
        deep_goal: also learn one vector per layer after the first, added to g's residual
            stream before that layer (:mod:`~compass_rl.modules.goal_depth`; they start at
            0, so at the start z is the paper's). False: the paper's g, at the input only.

    Examples:
        >>> from compass_rl.language.engines import engine_config, make_engine
        >>> engine = make_engine(engine_config("tiny"))
        >>> reasoner = LMReasoner(engine=engine)
        >>> reasoner.set_programs([engine.prompt_ids("go east")])
        >>> td = TensorDict({"agents": {"feedback": torch.zeros(1, 3, 64),
        ...                             "program_index": torch.zeros(1, 3, dtype=torch.long)}},
        ...                 batch_size=[1])
        >>> reasoner(td)["agents", "z"].shape
        torch.Size([1, 3, 64])
    """

    def __init__(self, *, engine: Engine, seed: int = 0, chunk_size: int = 16,
                 goal_tokens: int = 1, goal_init: torch.Tensor | None = None,
                 deep_goal: bool = False):
        super().__init__()
        if not isinstance(engine, Engine):
            raise TypeError(f"engine must be a compass_rl Engine, got {type(engine).__name__}: "
                            "build one with compass_rl.language.engines.make_engine")
        if chunk_size < 1:
            raise ValueError(f"chunk_size={chunk_size} is invalid: it must be >= 1")
        if isinstance(goal_tokens, bool) or not isinstance(goal_tokens, int) or goal_tokens < 1:
            raise ValueError(f"goal_tokens={goal_tokens!r} is invalid: give a whole number >= 1 "
                             "(1: the paper's single goal token)")
        if not isinstance(deep_goal, bool):
            raise ValueError(f"deep_goal={deep_goal!r} is invalid: set model.goal.deep to true or "
                             "false")
        if deep_goal and engine.ell < 2:
            raise ValueError(f"deep_goal=true needs an extraction depth of at least 2 layers, "
                             f"engine {engine.config.name!r} reads z after {engine.ell}")
        self.in_keys = [FEEDBACK, PROGRAM_INDEX]
        self.out_keys = [Z]
        self.engine = engine  # a plain attribute: the frozen LM is not a parameter of ours
        self.chunk_size = chunk_size
        d = engine.hidden_size
        gen = torch.Generator().manual_seed(seed)
        direction = torch.randn(goal_tokens, d, generator=gen)
        # On the scale of the LM's own tokens; they need not lie on the language manifold.
        tokens = direction / direction.norm(dim=-1, keepdim=True) * engine.embedding_norm()
        if goal_init is not None:
            if goal_init.shape != (d,):
                raise ValueError(f"goal_init has shape {tuple(goal_init.shape)}: give one "
                                 f"token's embedding, shape ({d},)")
            tokens[0] = goal_init.detach().float().cpu()
        tokens = tokens.to(device=engine.device, dtype=torch.float32)
        # float32 master copies (AdamW on bf16 weights loses small updates); cast per step.
        # g is the last (drawn first, so goal_tokens=1 keeps the paper's g of this seed).
        self.goal = nn.Parameter(tokens[0])
        #: ``[goal_tokens - 1, d_LM]`` learned tokens between f and g (None: the paper's pair)
        self.goal_prefix = nn.Parameter(tokens[1:]) if goal_tokens > 1 else None
        #: ``[ℓ - 1, d_LM]`` added to g before layers 1 … ℓ - 1 (None: the paper's g)
        self.goal_layers = None
        if deep_goal:
            self.goal_layers = nn.Parameter(torch.zeros(engine.ell - 1, d,
                                                        device=engine.device))
            goal_depth.install(engine.model.get_decoder().layers)
        #: tokens of every reasoning step's LM pass: f, the goal prefix and g
        self.loop_tokens = 1 + goal_tokens
        self.register_buffer("z_mean", torch.zeros(d, device=engine.device))
        self.register_buffer("z_std", torch.ones(d, device=engine.device))
        #: the stored programs (:meth:`set_programs`)
        self.cache: ProgramCache | None = None
        # the f whose keys and values the cache keeps (:meth:`step_at_rest`)
        self._rest: torch.Tensor | None = None
        # Grouped-query attention inside SDPA instead of repeating K/V per query head: the
        # loop step is bound by K/V memory traffic, and on CPU this saves ~40% of it.
        self.sdpa_gqa = engine.device.type == "cpu"

    def _attention(self):
        """Context in which transformers' SDPA path uses grouped-query attention natively."""
        if not self.sdpa_gqa:
            return contextlib.nullcontext()
        return _environ("TRANSFORMERS_SDPA_FORCE_GQA", "1")

    @property
    def embedding_dim(self) -> int:
        """``d_LM``: the width of ``f``, ``g`` and ``z``."""
        return self.engine.hidden_size

    # ----------------------------------------------------------------- the prefix cache
    @torch.no_grad()
    def encode(self, programs: list[list[int]]) -> PrefixCache:
        """Run each program P ‖ T once through the first ℓ layers and keep its keys/values."""
        if not programs:
            raise ValueError("no programs given: pass one token-id list per distinct program")
        for k, p in enumerate(programs):
            if len(p) == 0:
                raise ValueError(f"program {k} is empty: a program needs at least the prompt")
            self.engine.check_length(len(p), what=f"program {k}")
        decoder = self.engine.decoder()
        width = max(len(p) for p in programs)
        ids, mask = _left_pad(programs, width, pad=self.engine.tokenizer.pad_token_id,
                              device=self.engine.device)
        keys: list[list[torch.Tensor]] = []
        values: list[list[torch.Tensor]] = []
        for start in range(0, len(programs), self.chunk_size):
            sl = slice(start, start + self.chunk_size)
            cache = DynamicCache(config=decoder.config)
            with self._attention():
                decoder(input_ids=ids[sl], attention_mask=mask[sl],
                        position_ids=_positions(mask[sl]), cache=cache, use_cache=True)
            for layer, (k, v, *_) in enumerate(cache):
                if start == 0:
                    keys.append([])
                    values.append([])
                keys[layer].append(k)
                values[layer].append(v)
        return PrefixCache(keys=[torch.cat(k) for k in keys],
                           values=[torch.cat(v) for v in values], mask=mask,
                           lengths=mask.sum(-1))

    def set_programs(self, programs: list[list[int]], *, budget_bytes: int | None = None,
                     progress: bool = False, store_dir: str | Path | None = None) -> None:
        """Load ``programs`` (distinct P ‖ T token lists; a step's ``index`` points into
        them). Without ``budget_bytes`` every program is encoded now, or read from
        ``store_dir`` where a run with the same engine, precision, ℓ and programs kept them
        (:meth:`store_name`); with it, programs are encoded when first read and the least
        recently read are evicted to stay within the budget
        (:class:`~compass_rl.modules.prefix_cache.ProgramCache`)."""
        store = None
        if store_dir is not None and budget_bytes is None:
            store = Path(store_dir) / self.store_name(programs)
        self.cache = ProgramCache(programs, self.encode, budget_bytes=budget_bytes,
                                  chunk=self.chunk_size, progress=progress, store=store)

    def store_name(self, programs: list[list[int]]) -> str:
        """The file name of ``programs``' encoded keys and values: a hash of everything they
        depend on (the engine, its precision and device, ℓ, the encoding chunk, the tokens)."""
        e = self.engine
        what = json.dumps([e.identity, e.precision, str(e.dtype), e.device.type, e.ell,
                           self.chunk_size, programs], sort_keys=True)
        return f"{e.config.name}-{hashlib.sha256(what.encode()).hexdigest()[:20]}.pt"

    @property
    def prefix(self) -> PrefixCache | None:
        """The pool of stored programs (without a budget, row i is program i)."""
        return None if self.cache is None else self.cache.pool

    @property
    def num_programs(self) -> int:
        """Programs loaded by :meth:`set_programs`."""
        return 0 if self.cache is None else len(self.cache)

    # ----------------------------------------------------------------- the latent update
    def step(self, feedback: torch.Tensor, index: torch.Tensor,
             prefix: PrefixCache | None = None) -> torch.Tensor:
        """Reasoning states of robots reading programs ``index`` with feedback tokens.

        Only the loop tokens run through the first ℓ layers; their queries meet the stored
        keys and values of each robot's program in grouped attention
        (:class:`~compass_rl.language.prefix_attention.PrefixGroups`): robots that read one
        program share its stored row, which is never copied per robot.

        Args:
            feedback: ``[*, d_LM]`` feedback tokens f.
            index: ``[*]`` row of ``prefix`` each robot reads.
            prefix: the cache to read; defaults to :attr:`prefix`.

        Returns:
            ``[*, d_LM]`` standardised reasoning states (float32).
        """
        lead = index.shape
        if feedback.shape != (*lead, self.embedding_dim):
            raise ValueError(f"feedback has shape {tuple(feedback.shape)}, expected "
                             f"{(*lead, self.embedding_dim)} (d_LM of engine "
                             f"{self.engine.config.name!r})")
        flat = self._checked_rows(index, prefix)
        rows = flat.numel()
        if rows == 0:
            return feedback.new_zeros(*lead, self.embedding_dim, dtype=torch.float32)
        if prefix is None:
            flat, prefix = self.cache.slots(flat), self.cache.pool
        groups = PrefixGroups.build(keys=prefix.keys, values=prefix.values, mask=prefix.mask,
                                    lengths=prefix.lengths, index=flat)
        dtype = self.engine.dtype
        tokens = torch.cat([feedback.reshape(rows, 1, -1).to(dtype), self._goals(rows, dtype)],
                           dim=1)
        positions = prefix.lengths[flat][:, None] + torch.arange(self.loop_tokens,
                                                                 device=flat.device)
        return self._run(tokens, positions, groups).reshape(*lead, -1)

    def step_at_rest(self, rest: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """:meth:`step` with every robot's f held at ``rest`` (``[d_LM]``; the language
        stage, the reader's pretraining, z's statistics).

        f then depends on the program alone, and so do its keys and values at every layer:
        they are computed once per stored program (without gradients: nothing learned
        reaches f) and kept beside its prefix, and a step runs only the goal tokens through
        the LM, about half the work of :meth:`step` forward and backward. The states equal
        :meth:`step`'s on ``rest`` to float rounding; gradients reach g and the goal prefix
        as there. The kept keys are recomputed for a new ``rest`` and for a program
        encoded again after eviction.

        Args:
            rest: ``[d_LM]`` the feedback token every robot holds.
            index: ``[*]`` program each robot reads.

        Returns:
            ``[*, d_LM]`` standardised reasoning states (float32).
        """
        if rest.shape != (self.embedding_dim,):
            raise ValueError(f"rest has shape {tuple(rest.shape)}, expected "
                             f"({self.embedding_dim},): one feedback token for every robot")
        lead = index.shape
        flat = self._checked_rows(index, None)
        rows = flat.numel()
        if rows == 0:
            return rest.new_zeros(*lead, self.embedding_dim, dtype=torch.float32)
        slots = self.cache.slots(flat)
        self._keep_rest(rest.detach(), slots)
        pool = self.cache.pool
        groups = PrefixGroups.build(keys=pool.keys, values=pool.values, mask=pool.mask,
                                    lengths=pool.lengths, index=slots,
                                    tail=(self.cache.rest_keys, self.cache.rest_values))
        positions = (pool.lengths[slots][:, None] + 1
                     + torch.arange(self.loop_tokens - 1, device=slots.device))
        z = self._run(self._goals(rows, self.engine.dtype), positions, groups)
        return z.reshape(*lead, -1)

    def _checked_rows(self, index: torch.Tensor, prefix: PrefixCache | None) -> torch.Tensor:
        """``index`` flattened onto the engine's device, refused unless every entry names a
        program of ``prefix`` (default: the loaded programs)."""
        if prefix is None and self.cache is None:
            raise RuntimeError("the reasoner has no programs: call set_programs(...) first")
        count = self.num_programs if prefix is None else len(prefix)
        flat = index.reshape(-1).to(self.engine.device)
        if flat.numel() and (int(flat.min()) < 0 or int(flat.max()) >= count):
            raise IndexError(f"program_index must lie in [0, {count}): the reasoner holds "
                             f"{count} programs")
        return flat

    def _run(self, tokens: torch.Tensor, positions: torch.Tensor,
             groups: PrefixGroups) -> torch.Tensor:
        """Standardised z at the last of ``tokens`` ``[R, Q, d_LM]`` after the first ℓ
        layers, their attention reading ``groups``."""
        with (lm_kernels.active(self._compiles(tokens.shape[0] * tokens.shape[1])),
              goal_depth.active(self.goal_layers)):
            out = self.engine.decoder()(inputs_embeds=tokens, position_ids=positions,
                                        use_cache=False, compass_prefix=groups)
        return self._standardise(out.last_hidden_state[:, -1].float())

    @torch.no_grad()
    def _keep_rest(self, rest: torch.Tensor, slots: torch.Tensor) -> None:
        """Compute and keep the keys and values of f = ``rest`` that are missing for this
        ``rest``: after every stored program without a cache budget, else after those in
        ``slots``."""
        cache = self.cache
        if (self._rest is None or self._rest.device != rest.device
                or not torch.equal(self._rest, rest)):
            cache.forget_rest()
            self._rest = rest.clone()
        pool = cache.pool
        # Every stored program at once, in fixed chunks, where none is ever evicted: a
        # program's kept keys then never depend on which step first read it (a resumed run
        # equals an uninterrupted one bit for bit); a bounded cache keeps those it reads.
        wanted = (torch.arange(len(pool), device=slots.device)
                  if cache.plan.budget_bytes is None else torch.unique(slots))
        need = wanted[~cache.rest_ready[wanted]]
        for chunk in need.split(REST_CHUNK) if need.numel() else ():
            groups = PrefixGroups.build(keys=pool.keys, values=pool.values, mask=pool.mask,
                                        lengths=pool.lengths, index=chunk, capture=True)
            f = rest.to(self.engine.dtype).expand(chunk.numel(), 1, -1)
            with lm_kernels.active(False):
                self.engine.decoder()(inputs_embeds=f, position_ids=pool.lengths[chunk][:, None],
                                      use_cache=False, compass_prefix=groups)
            cache.keep_rest(chunk, [k for k, _ in groups.captured],
                            [v for _, v in groups.captured])

    def _compiles(self, token_rows: int) -> bool:
        """Whether a step of ``token_rows`` token rows runs the compiled LM blocks."""
        return self.engine.compiled_kernels and token_rows >= lm_kernels.MIN_ROWS

    def _goals(self, rows: int, dtype: torch.dtype) -> torch.Tensor:
        """``[rows, goal_tokens, d_LM]``: the goal prefix, then g."""
        g = self.goal[None]
        tokens = g if self.goal_prefix is None else torch.cat([self.goal_prefix, g])
        return tokens.to(dtype).expand(rows, -1, -1)

    @torch.no_grad()
    def warm_up(self, robots: int) -> None:
        """Build the compiled blocks (``engine.kernels``) of a step of ``robots`` robots now,
        by one discarded step on program 0, so that a flight timed against the wall clock
        does not compile in its first reasoning step. A no-op where that step runs eager."""
        if self.cache is None or not self._compiles(robots * self.loop_tokens):
            return
        self.step(torch.zeros(robots, self.embedding_dim, device=self.engine.device),
                  torch.zeros(robots, dtype=torch.long, device=self.engine.device))

    def full_forward(self, feedback: torch.Tensor, programs: list[list[int]]) -> torch.Tensor:
        """Reference: the whole program [P ‖ T ‖ f ‖ goal prefix ‖ g] per robot, uncached
        (g's layer vectors added as in :meth:`step`).

        Args:
            feedback: ``[R, d_LM]``.
            programs: ``R`` token-id lists.
        """
        if feedback.shape != (len(programs), self.embedding_dim):
            raise ValueError(f"feedback has shape {tuple(feedback.shape)}, expected "
                             f"{(len(programs), self.embedding_dim)}")
        width = max(len(p) for p in programs)
        ids, mask = _left_pad(programs, width, pad=self.engine.tokenizer.pad_token_id,
                              device=self.engine.device)
        rows = len(programs)
        dtype = self.engine.dtype
        embeds = torch.cat([self.engine.embed(ids), feedback[:, None].to(dtype),
                            self._goals(rows, dtype)], dim=1)
        mask = torch.cat([mask, mask.new_ones(rows, self.loop_tokens)], dim=-1)
        with self._attention(), goal_depth.active(self.goal_layers):
            out = self.engine.decoder()(inputs_embeds=embeds, attention_mask=mask,
                                        position_ids=_positions(mask), use_cache=False)
        return self._standardise(out.last_hidden_state[:, -1].float())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = self.step(tensordict.get(FEEDBACK), tensordict.get(PROGRAM_INDEX))
        tensordict.set(Z, z)
        return tensordict

    # ----------------------------------------------------------------- standardisation
    @torch.no_grad()
    def calibrate(self, z_raw: torch.Tensor, *, eps: float = 1e-3) -> None:
        """Set the per-dimension mean and std from raw states ``[M, d_LM]``.

        LM hidden states carry a few dimensions with huge, nearly constant values; without
        this, they drown the command in the backbone's input.
        """
        if z_raw.ndim != 2 or z_raw.shape[-1] != self.embedding_dim or z_raw.shape[0] < 2:
            raise ValueError(f"calibrate needs raw states [M >= 2, {self.embedding_dim}], got "
                             f"{tuple(z_raw.shape)}")
        self.z_mean.copy_(z_raw.mean(0))
        self.z_std.copy_(z_raw.std(0).clamp_min(eps))

    def reset_standardisation(self) -> None:
        """Back to the identity (raw states)."""
        self.z_mean.zero_()
        self.z_std.fill_(1.0)

    def _standardise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.z_mean) / self.z_std


@contextlib.contextmanager
def _environ(name: str, value: str):
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def _left_pad(programs, width, *, pad, device):
    ids = torch.full((len(programs), width), pad, dtype=torch.long, device=device)
    mask = torch.zeros((len(programs), width), dtype=torch.long, device=device)
    for row, p in enumerate(programs):
        ids[row, width - len(p):] = torch.as_tensor(p, dtype=torch.long)
        mask[row, width - len(p):] = 1
    return ids, mask


def _positions(mask: torch.Tensor) -> torch.Tensor:
    """Position ids that start at 0 on each row's first real token."""
    return (mask.cumsum(-1) - 1).clamp_min(0)
