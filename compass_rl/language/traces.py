"""Thinking traces: sampling with the full LM, and an on-disk store to reuse them.

A store is a folder written by one engine under one wrapper version
(``manifest.json``); each entry is a JSON file holding every trace of one prompt under one
key (engine, wrapper version, prompt, rose, sampling settings, seed) and a SHA-256 checksum
of its content. Entries are written atomically; an interrupted generation resumes from the
entries already written (a prompt whose entry is incomplete gets only its missing traces),
and a corrupt entry is detected and regenerated. People read a store with

    python -m compass_rl.language.traces list outputs/traces/smollm2
    python -m compass_rl.language.traces show outputs/traces/smollm2 --prompt "go east"
"""

from __future__ import annotations

import argparse
import hashlib
import json
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm
from transformers import (LogitsProcessor, LogitsProcessorList, TemperatureLogitsWarper,
                          TopKLogitsWarper, TopPLogitsWarper)

from compass_rl.language.corpus import CLASS_SPECS, WRAPPER_VERSION, build_corpus
from compass_rl.errors import ConfigError
from compass_rl.io import write_json_atomic


@dataclass(frozen=True)
class SamplingConfig:
    """How traces are sampled (paper: temperature 0.6, top-p 0.95, top-k 20, 160 tokens)."""

    temperature: float = 0.6
    top_p: float = 0.95
    top_k: int = 20
    max_new_tokens: int = 160

    def __post_init__(self):
        if not self.temperature > 0:
            raise ValueError(f"sampling.temperature={self.temperature} is invalid: it must be > 0")
        if not 0 < self.top_p <= 1:
            raise ValueError(f"sampling.top_p={self.top_p} is invalid: it must lie in (0, 1]")
        if self.top_k < 1:
            raise ValueError(f"sampling.top_k={self.top_k} is invalid: it must be >= 1")
        if self.max_new_tokens < 0:
            raise ValueError(f"sampling.max_new_tokens={self.max_new_tokens} is invalid: "
                             "use 0 for no trace or a positive length")


class CorruptTraceError(ValueError):
    """An entry whose checksum does not match its content."""


@dataclass(frozen=True)
class TraceSet:
    """The traces of one prompt under one key.

    Attributes:
        prompt: the operator's command.
        key: the full key the traces were sampled under.
        token_ids: one token-id list per trace (without the end-of-text token).
        texts: the decoded traces.
    """

    prompt: str
    key: dict
    token_ids: list[list[int]]
    texts: list[str]

    def __len__(self) -> int:
        return len(self.token_ids)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


class TraceStore:
    """A folder of thinking traces written by one engine under one wrapper version.

    Args:
        root: the store's folder (created if missing).
        engine: the engine's identity (:attr:`compass_rl.language.engines.Engine.identity`).
        wrapper_version: version of the multiple-choice wrapper.

    Raises:
        ValueError: the folder holds traces of another engine or wrapper version.
    """

    def __init__(self, root: str | Path, *, engine: dict,
                 wrapper_version: str = WRAPPER_VERSION):
        self.root = Path(root)
        self.engine = dict(engine)
        self.wrapper_version = wrapper_version
        manifest = {"engine": self.engine, "wrapper_version": wrapper_version}
        path = self.root / "manifest.json"
        if path.is_file():
            found = read_manifest(path)
            if found != manifest:
                theirs = found.get("engine", {})
                differ = sorted(k for k in set(theirs) | set(self.engine)
                                if theirs.get(k) != self.engine.get(k))
                if found.get("wrapper_version") != wrapper_version:
                    differ.append("wrapper_version")
                raise ValueError(
                    f"trace store {self.root} was written by engine {theirs.get('name')!r} "
                    f"under wrapper {found.get('wrapper_version')!r}; this engine "
                    f"{self.engine.get('name')!r} under {wrapper_version!r} differs in "
                    f"{differ}: point traces_dir at another folder")
        else:
            write_json_atomic(path, manifest)

    def key(self, prompt: str, *, rose: int, sampling: SamplingConfig, seed: int) -> dict:
        """The key of one prompt's traces."""
        return {"engine": self.engine, "wrapper_version": self.wrapper_version, "prompt": prompt,
                "rose": rose, "sampling": asdict(sampling), "seed": seed}

    def path(self, key: dict) -> Path:
        return self.root / "entries" / f"{_digest(key)[:24]}.json"

    def get(self, key: dict) -> TraceSet | None:
        """The stored traces of ``key``, or ``None``.

        Raises:
            CorruptTraceError: the entry's content does not match its checksum.
        """
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text())
            body = {k: entry[k] for k in ("key", "traces")}
            ok = entry["checksum"] == _digest(body) and entry["key"] == key
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise CorruptTraceError(f"trace entry {path} is unreadable ({err}): delete it or "
                                    "rerun generate_traces, which regenerates it") from err
        if not ok:
            raise CorruptTraceError(f"trace entry {path} fails its checksum: delete it or rerun "
                                    "generate_traces, which regenerates it")
        return TraceSet(prompt=key["prompt"], key=key,
                        token_ids=[t["token_ids"] for t in entry["traces"]],
                        texts=[t["text"] for t in entry["traces"]])

    def put(self, key: dict, token_ids: list[list[int]], texts: list[str]) -> Path:
        """Write (atomically) the traces of ``key``, replacing any previous entry."""
        body = {"key": key, "traces": [{"token_ids": list(map(int, ids)), "text": text}
                                       for ids, text in zip(token_ids, texts, strict=True)]}
        return write_json_atomic(self.path(key), {**body, "checksum": _digest(body)})

    def entries(self) -> list[dict]:
        """A summary per entry: prompt, traces, seed, sampling, file, ok (checksum)."""
        rows = []
        for path in sorted((self.root / "entries").glob("*.json")):
            try:
                entry = json.loads(path.read_text())
                key = entry["key"]
                self.get(key)
                ok = self.path(key) == path
            except (CorruptTraceError, json.JSONDecodeError, KeyError, TypeError):
                rows.append({"file": path.name, "ok": False})
                continue
            rows.append({"file": path.name, "ok": ok, "prompt": key["prompt"],
                         "traces": len(entry["traces"]), "seed": key["seed"], "rose": key["rose"],
                         "sampling": key["sampling"]})
        return rows


def generate_traces(engine, store: TraceStore, prompts: list[str], *, k: int,
                    sampling: SamplingConfig, seed: int = 0, rose: int = 8,
                    batch_size: int = 16, mix_prompts: bool = False,
                    progress: bool = True) -> dict:
    """Make sure ``store`` holds ``k`` traces of every prompt; sample the missing ones.

    Traces are sampled with the full LM, up to ``batch_size`` traces of one prompt per
    generate call, and each trace from its own seed, :func:`trace_seed` ``(seed, prompt,
    trace index)``. No prompt shares a batch with another (padding to a longer prompt
    changes the rounding of bfloat16 logits, hence the samples), so an entry regenerated
    after a corruption or an interruption holds exactly the traces the first run sampled,
    whatever the other prompts. A prompt's entry is written as soon as its traces are
    complete, so an interrupted run loses at most the prompt in flight.

    ``mix_prompts=True`` fills each call with traces of several prompts of the same length
    in tokens (so none is padded), for speed where prompts have few traces each (k = 1:
    one row per call otherwise). Each trace still draws from its own seed, but its logits
    are computed in a batch of other prompts, so an entry regenerated later may differ
    from it wherever float rounding moves a pick, and an interruption loses the prompts of
    the call in flight.

    Returns:
        Counts: ``prompts``, ``reused``, ``sampled`` (traces), ``corrupt`` (regenerated).
    """
    if k < 1:
        raise ValueError(f"k={k} is invalid: sample at least one trace per prompt")
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} is invalid: it must be >= 1")
    if not prompts:
        raise ValueError("no prompts selected: widen the selection (prompts.classes / split)")
    stats = {"prompts": len(prompts), "reused": 0, "sampled": 0, "corrupt": 0}
    have: dict[str, TraceSet] = {}
    batches: list[list[tuple[str, int]]] = []
    by_width: dict[int, list[tuple[str, int]]] = {}  # mix_prompts: missing traces per length
    for prompt in dict.fromkeys(prompts):
        key = store.key(prompt, rose=rose, sampling=sampling, seed=seed)
        try:
            found = store.get(key)
        except CorruptTraceError:
            found, stats["corrupt"] = None, stats["corrupt"] + 1
        found = found or TraceSet(prompt=prompt, key=key, token_ids=[], texts=[])
        have[prompt] = found
        if len(found) >= k:
            stats["reused"] += 1
        missing = [(prompt, j) for j in range(len(found), k)]
        if mix_prompts:
            width = len(engine.prompt_ids(prompt, rose=rose))
            by_width.setdefault(width, []).extend(missing)
        else:
            batches += [missing[i:i + batch_size] for i in range(0, len(missing), batch_size)]
    for missing in by_width.values():
        batches += [missing[i:i + batch_size] for i in range(0, len(missing), batch_size)]
    remaining = Counter(prompt for batch in batches for prompt, _ in batch)
    bar = tqdm(total=sum(remaining.values()), desc=f"traces ({engine.config.name})",
               unit="trace", disable=not progress)
    for batch in batches:
        new_ids = sample_traces(engine, [p for p, _ in batch], sampling=sampling, rose=rose,
                                seeds=[trace_seed(seed, p, j) for p, j in batch])
        for (prompt, _), ids in zip(batch, new_ids):
            ts = have[prompt]
            ts.token_ids.append(ids)
            ts.texts.append(engine.tokenizer.decode(ids))
            remaining[prompt] -= 1
            if remaining[prompt] == 0:
                store.put(ts.key, ts.token_ids, ts.texts)
        stats["sampled"] += len(batch)
        bar.update(len(batch))
    bar.close()
    return stats


def trace_seed(seed: int, prompt: str, index: int) -> int:
    """The seed of trace ``index`` of ``prompt`` under the store seed ``seed``."""
    return int(_digest([seed, prompt, index])[:8], 16)


class RowSampler(LogitsProcessor):
    """Samples every row's next token with that row's own uniform draws.

    Each row draws its ``max_new_tokens`` uniforms up front from a generator seeded by its
    own seed. Per step it applies the sampling warpers (temperature, top-k, top-p, in
    ``generate``'s order), picks by inverse CDF with the step's uniform, and leaves only
    that token's score finite, so greedy decoding emits it. A row's draws depend on its
    seed alone, never on the rows that share its batch.

    The warpers and the CDF run on the top-k candidates alone (the rest of a vocabulary of
    up to 262k tokens has probability zero after top-k); where a tie at the top-k boundary
    or among the candidates would make that differ from transformers' warpers over the
    whole vocabulary, the step runs them instead.
    """

    def __init__(self, sampling: SamplingConfig, seeds: list[int], device):
        self.sampling = sampling
        self.warpers = [TemperatureLogitsWarper(sampling.temperature),
                        TopKLogitsWarper(top_k=sampling.top_k)]
        if sampling.top_p < 1.0:
            self.warpers.append(TopPLogitsWarper(top_p=sampling.top_p))
        self.uniforms = torch.stack([  # [step, row]
            torch.rand(sampling.max_new_tokens, generator=torch.Generator().manual_seed(s),
                       dtype=torch.float64) for s in seeds], dim=1).to(device)
        self.step = 0

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        u = self.uniforms[self.step].unsqueeze(1)
        self.step += 1
        picks = self.pick_among_top_k(scores, u)
        if picks is None:
            picks = self.pick_full(input_ids, scores, u)
        only = torch.full_like(scores, float("-inf"))
        return only.scatter_(1, picks, 0.0)

    def pick_full(self, input_ids, scores: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[rows, 1]`` picks through transformers' warpers over the whole vocabulary."""
        for warper in self.warpers:
            scores = warper(input_ids, scores)
        cdf = torch.softmax(scores.double(), dim=-1).cumsum(-1)
        cdf = cdf / cdf[:, -1:]
        return torch.searchsorted(cdf, u, right=True).clamp_(max=scores.shape[-1] - 1)

    def pick_among_top_k(self, scores: torch.Tensor, u: torch.Tensor) -> torch.Tensor | None:
        """:meth:`pick_full` on the top-k candidates; None where ties make them differ."""
        k = min(self.sampling.top_k, scores.shape[-1])
        scaled = scores / self.sampling.temperature
        vals, idx = scaled.topk(k, dim=-1)  # descending
        if (not torch.isfinite(vals).all() or (vals[:, 1:] == vals[:, :-1]).any()
                or ((scaled >= vals[:, -1:]).sum(-1) != k).any()):
            return None
        keep = torch.ones_like(vals, dtype=torch.bool)
        if self.sampling.top_p < 1.0:  # TopPLogitsWarper on the candidates, ascending
            mass = vals.flip(-1).softmax(-1).cumsum(-1)
            remove = mass <= (1 - self.sampling.top_p)
            remove[..., -1:] = False
            keep = ~remove.flip(-1)
        order = idx.argsort(-1)  # the CDF runs in vocabulary order, as over the whole
        idx, vals, keep = idx.gather(-1, order), vals.gather(-1, order), keep.gather(-1, order)
        cdf = vals.double().masked_fill(~keep, float("-inf")).softmax(-1).cumsum(-1)
        cdf = cdf / cdf[:, -1:]
        return idx.gather(-1, torch.searchsorted(cdf, u, right=True).clamp_(max=k - 1))


@torch.no_grad()
def sample_traces(engine, prompts: list[str], *, sampling: SamplingConfig,
                  seeds: list[int] | None = None, rose: int = 8) -> list[list[int]]:
    """One sampled trace per entry of ``prompts`` (one batched generate call).

    Args:
        engine: the reasoning engine.
        prompts: the commands, one per trace.
        sampling: temperature, top-p, top-k and length.
        seeds: one seed per entry of ``prompts``; a row's random draws depend on its seed
            only, whatever the batch. ``None``: row ``r`` draws from
            ``trace_seed(0, prompts[r], r)``.
        rose: the wrapper's options (8 or 16).
    """
    if seeds is None:
        seeds = [trace_seed(0, p, r) for r, p in enumerate(prompts)]
    if len(seeds) != len(prompts):
        raise ValueError(f"{len(seeds)} seeds for {len(prompts)} prompts: give one seed per prompt")
    if sampling.max_new_tokens == 0:
        return [[] for _ in prompts]
    prompt_ids = [engine.prompt_ids(p, rose=rose) for p in prompts]
    for p, ids in zip(prompts, prompt_ids):
        engine.check_length(len(ids) + sampling.max_new_tokens, what=f"prompt {p[:40]!r} + trace")
    width = max(map(len, prompt_ids))
    pad = engine.tokenizer.pad_token_id
    ids = torch.full((len(prompts), width), pad, dtype=torch.long)
    mask = torch.zeros_like(ids)
    for row, p in enumerate(prompt_ids):
        ids[row, width - len(p):] = torch.tensor(p)
        mask[row, width - len(p):] = 1
    sampler = RowSampler(sampling, list(seeds), engine.device)
    out = engine.model.generate(
        input_ids=ids.to(engine.device), attention_mask=mask.to(engine.device),
        do_sample=False, temperature=None, top_p=None, top_k=None,
        logits_processor=LogitsProcessorList([sampler]),
        max_new_tokens=sampling.max_new_tokens, pad_token_id=pad)
    stops = {engine.tokenizer.eos_token_id, pad, *_as_list(engine.model.generation_config.eos_token_id)}
    traces = []
    for row in out[:, width:].tolist():
        cut = next((i for i, t in enumerate(row) if t in stops), len(row))
        traces.append(row[:cut])
    return traces


def _as_list(value) -> list:
    if value is None:
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


def programs_for(engine, traces: TraceSet, *, rose: int = 8) -> list[list[int]]:
    """The programs P ‖ T of a trace set, one per trace."""
    prompt = engine.prompt_ids(traces.prompt, rose=rose)
    return [prompt + list(t) for t in traces.token_ids]


#: The classes the paper trains on (above the rule of its corpus table).
TRAINING_CLASSES = ("plain", "abbreviation", "opposite", "map", "clock", "numeric", "hold")


def select_prompts(*, split: str = "train", classes: list[str] | None = None,
                   per_class: int | None = None, text: list[str] | None = None,
                   seed: int = 0) -> list[str]:
    """Commands to sample traces for: explicit ``text``, or a seeded corpus draw.

    Args:
        split: corpus split.
        classes: corpus classes; ``None`` means :data:`TRAINING_CLASSES`.
        per_class: prompts drawn per class (seeded); ``None`` takes them all.
        text: explicit commands; overrides the corpus selection.
        seed: corpus seed (split and draw).
    """
    if text is not None:
        prompts = [str(t) for t in ([text] if isinstance(text, str) else text)]
        if not prompts or any(not p.strip() for p in prompts):
            raise ValueError("prompts.text holds an empty command: give non-empty commands")
        return prompts
    if per_class is not None and per_class < 1:
        raise ValueError(f"prompts.per_class={per_class} is invalid: use >= 1 or null for all")
    corpus = build_corpus(seed)
    out: list[str] = []
    for klass in classes or TRAINING_CLASSES:
        if klass not in CLASS_SPECS:
            raise ValueError(f"unknown corpus class {klass!r}: choose from {sorted(CLASS_SPECS)}")
        pool = [p.text for p in corpus.select(split=split, klass=klass)]
        if per_class is not None and per_class < len(pool):
            pool = [pool[i] for i in sorted(torch.randperm(
                len(pool), generator=torch.Generator().manual_seed(seed))[:per_class].tolist())]
        out += pool
    if not out:
        raise ValueError(f"no corpus prompts in split {split!r} for classes {classes}: "
                         "vague and secondary are test-only (prompts.split=test)")
    return out


def read_manifest(path: Path) -> dict:
    """A trace store's ``manifest.json``, or one line saying it cannot be read."""
    try:
        found = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"trace store manifest {path} is unreadable ({err}): delete it and "
                          "rerun (the store rewrites it; entries keep their own keys and "
                          "checksums)") from None
    if not isinstance(found, dict):
        raise ConfigError(f"trace store manifest {path} is not a JSON object: delete it and rerun")
    return found


def _read_manifest(root: Path) -> dict:
    path = root / "manifest.json"
    if not path.is_file():
        raise SystemExit(f"{root} is not a trace store (no manifest.json): pass the folder "
                         "generate_traces wrote (traces_dir)")
    return read_manifest(path)


def main(argv: list[str] | None = None) -> None:
    """``python -m compass_rl.language.traces list|show|verify DIR``."""
    parser = argparse.ArgumentParser(prog="python -m compass_rl.language.traces",
                                     description="List, read or verify a thinking-trace store.")
    parser.add_argument("action", choices=("list", "show", "verify"))
    parser.add_argument("root", type=Path)
    parser.add_argument("--prompt", help="show: only this prompt's traces")
    args = parser.parse_args(argv)
    manifest = _read_manifest(args.root)
    store = TraceStore(args.root, engine=manifest["engine"],
                       wrapper_version=manifest["wrapper_version"])
    rows = store.entries()
    if args.action == "list":
        print(f"engine {manifest['engine']['name']} · wrapper {manifest['wrapper_version']} · "
              f"{len(rows)} entries")
        for r in rows:
            status = "ok " if r["ok"] else "BAD"
            print(f"{status} {r['file']}  " + (f"{r['traces']:3d} traces  seed {r['seed']}  "
                                               f"rose {r['rose']}  {r['prompt']!r}" if r["ok"] else ""))
    elif args.action == "show":
        for r in rows:
            if not r["ok"] or (args.prompt and r["prompt"] != args.prompt):
                continue
            entry = json.loads((args.root / "entries" / r["file"]).read_text())
            print(f"== {r['prompt']!r} ({r['traces']} traces, seed {r['seed']})")
            for j, t in enumerate(entry["traces"]):
                print(f"-- trace {j} ({len(t['token_ids'])} tokens)\n{t['text']}")
    else:
        bad = [r["file"] for r in rows if not r["ok"]]
        print(f"{len(rows) - len(bad)} ok, {len(bad)} corrupt" + "".join(f"\n  {b}" for b in bad))
        raise SystemExit(1 if bad else 0)


if __name__ == "__main__":
    main()
