"""Programs of new commands for a trained policy in flight.

A trained :class:`~compass_rl.modules.policy.CompassPolicy` reads each robot's program (wrapped
prompt ‖ thinking trace ‖ cue) from its :class:`~compass_rl.modules.policy.ProgramTable`, whose rows
point into the reasoner's :class:`~compass_rl.modules.prefix_cache.ProgramCache`.
:class:`ProgramBank` adds the programs of a command the policy was not loaded with: it
reads or samples the command's traces from the run's trace store
(:func:`compass_rl.policies.load_programs`, as ``load_trained_policy`` does), encodes only
the new programs (the stored keys and values of the others are copied over), and gives back
a new cache and table, which :meth:`ProgramBank.install` swaps in between two control steps.
Free text that is not in the corpus gets an index of its own past the corpus's last one, so
that several free-text commands can be flown side by side.
"""

from __future__ import annotations

from dataclasses import dataclass

from compass_rl.config import Command
from compass_rl.language.corpus import build_corpus, Corpus, Prompt
from compass_rl.modules.prefix_cache import ProgramCache
from compass_rl.modules.policy import ProgramTable
from compass_rl.language.traces import SamplingConfig, TraceStore
from compass_rl.checkpoint import load_checkpoint, RUN_KEYS
from compass_rl.policies import load_programs


@dataclass(frozen=True, kw_only=True)
class TraceSettings:
    """How the run's programs were made (its config's ``traces`` group).

    Attributes:
        k: traces per prompt.
        sampling: how missing traces are sampled.
        seed: the trace store's seed.
        rose: the multiple-choice wrapper (8 or 16 directions).
        cue: the text every program ends with, or the texts robots read in turn.
    """

    k: int
    sampling: SamplingConfig
    seed: int
    rose: int
    cue: str | tuple[str, ...] = ""

    @classmethod
    def from_config(cls, traces: dict) -> "TraceSettings":
        """From a checkpoint config's ``traces`` group."""
        return cls(k=int(traces["k"]), sampling=SamplingConfig(**traces["sampling"]),
                   seed=int(traces["seed"]), rose=int(traces["rose"]),
                   cue=_cue(traces.get("cue", "") or ""))


def _cue(cue) -> str | tuple[str, ...]:
    """A config's ``traces.cue`` as one text or a tuple of texts (the settings stay frozen)."""
    return cue if isinstance(cue, str) else tuple(cue)


@dataclass
class Prepared:
    """A command's programs, encoded and ready to be installed.

    Attributes:
        index: the prompt index the env gives the robots flying it.
        cache: the reasoner's new program cache (old programs and the new ones).
        table: the new program table.
        programs: every distinct program of the new cache.
        rows: the table's rows ``{prompt index: program ids}``.
    """

    index: int
    cache: ProgramCache | None
    table: ProgramTable | None
    programs: list[list[int]]
    rows: dict[int, list[int]]


class ProgramBank:
    """The commands a trained policy can fly, and the programs of new ones.

    Args:
        policy: a trained CompassPolicy with a program table (``language`` or ``loop``
            stage, not the language-only ablation).
        store: the run's trace store.
        corpus: the run's command corpus.
        traces: how the run's programs were made.
        free: free-text commands already in the table, ``{text: prompt index}`` (the one
            ``load_trained_policy`` was given sits at ``-1``).
    """

    def __init__(self, policy, *, store: TraceStore, corpus: Corpus, traces: TraceSettings,
                 free: dict[str, int] | None = None):
        if getattr(policy, "programs", None) is None or policy.reasoner is None:
            raise ValueError("this policy reads no program table: it flies without programs")
        if policy.reasoner.cache.plan.budget_bytes is not None:
            raise ValueError("live flight adds programs to a prefix cache without a budget: "
                             "load the policy with every program stored")
        self.policy, self.store, self.corpus, self.traces = policy, store, corpus, traces
        self.engine = policy.reasoner.engine
        self.free = dict(free or {})

    def index_of(self, command: Command) -> int:
        """The prompt index robots flying ``command`` are given: the corpus index of a corpus
        prompt, else the free-text index (a new one for a text not seen before)."""
        found = self.corpus.find(command.text)
        if found is not None:
            return found.index
        if command.text not in self.free:
            taken = [i for i in self.free.values() if i >= 0]
            self.free[command.text] = max([len(self.corpus) - 1, *taken]) + 1
        return self.free[command.text]

    def has(self, index: int) -> bool:
        """Whether the policy's table holds programs for prompt ``index``."""
        return index in self.policy.programs.rows()

    def prepare(self, command: Command, *, progress: bool = False) -> Prepared:
        """Read or sample the traces of ``command`` and encode its new programs (seconds on a
        CPU; the policy keeps flying meanwhile: nothing it reads is changed here)."""
        index = self.index_of(command)
        rows = self.policy.programs.rows()
        cache = self.policy.reasoner.cache
        if index in rows:
            return Prepared(index=index, cache=None, table=None, programs=cache.programs,
                            rows=rows)
        found = self.corpus.find(command.text)
        prompt = found or Prompt(index=index, klass="free", text=command.text,
                                 surface=command.text, template=-1, heading=command.heading,
                                 speed=command.speed, split="test", heldout_template=True)
        t = self.traces
        new, new_rows, _ = load_programs(self.engine, self.store, [prompt], k=t.k,
                                         sampling=t.sampling, seed=t.seed, rose=t.rose,
                                         cue=t.cue, progress=progress)
        programs = list(cache.programs)
        seen = {tuple(p): i for i, p in enumerate(programs)}
        for p in new:
            seen.setdefault(tuple(p), len(programs))
            if seen[tuple(p)] == len(programs):
                programs.append(list(p))
        rows[index] = [seen[tuple(new[i])] for i in new_rows[prompt.index]]
        new_cache = cache.extended(programs)
        table = ProgramTable(rows).to(self.policy.programs.table.device)
        return Prepared(index=index, cache=new_cache, table=table, programs=programs, rows=rows)

    def install(self, prepared: Prepared) -> None:
        """Swap the prepared cache and table in (call it between two control steps)."""
        if prepared.cache is None:
            return
        self.policy.reasoner.cache = prepared.cache
        self.policy.programs = prepared.table


def bank_for_checkpoint(policy, path, command: Command) -> ProgramBank | None:
    """The :class:`ProgramBank` of a policy ``load_trained_policy(path, commands=[command])``
    built (None for an oracle-stage policy, which reads the command itself).

    Raises:
        ValueError: the language-only ablation (it writes its programs from the state at
            every step, for the commands it was loaded with only).
    """
    if policy.stage == "oracle":
        return None
    if policy.describer is not None:
        raise ValueError("the language-only ablation writes its programs from the state at "
                         "every step for the commands it was loaded with: fly it with "
                         "recipes/fly.py, or fly a COMPASS checkpoint live")
    cfg = load_checkpoint(path, expect=RUN_KEYS)["config"]
    corpus = build_corpus(cfg["data"]["corpus_seed"])
    store = TraceStore(cfg["traces"]["dir"], engine=policy.reasoner.engine.identity)
    free = {} if corpus.find(command.text) else {command.text: -1}
    return ProgramBank(policy, store=store, corpus=corpus,
                       traces=TraceSettings.from_config(cfg["traces"]), free=free)
