"""Thinking traces: sampling, the store's resume / corruption handling, the CLI, the recipe."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from compass_rl.language import traces as traces_mod
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.language.traces import (CorruptTraceError, SamplingConfig, TraceStore, generate_traces,
                               programs_for, sample_traces, select_prompts, trace_seed)

ROOT = Path(__file__).resolve().parents[1]
SHORT = SamplingConfig(max_new_tokens=12)
PROMPTS = ["go east", "steer to SE", "stop"]


@pytest.fixture(scope="module")
def tiny():
    return make_engine(engine_config("tiny"))


@pytest.fixture
def store(tmp_path, tiny):
    return TraceStore(tmp_path / "traces", engine=tiny.identity)


def _generate(tiny, store, k, prompts=PROMPTS, **kwargs):
    return generate_traces(tiny, store, prompts, k=k, sampling=SHORT, progress=False,
                           batch_size=4, **kwargs)


def _key(store, prompt, seed=0):
    return store.key(prompt, rose=8, sampling=SHORT, seed=seed)


def test_generate_then_reuse_then_extend(tiny, store):
    first = _generate(tiny, store, 2)
    assert first == {"prompts": 3, "reused": 0, "sampled": 6, "corrupt": 0}
    kept = store.get(_key(store, "go east"))
    assert len(kept) == 2 and all(len(t) <= 12 for t in kept.token_ids)
    assert _generate(tiny, store, 2)["sampled"] == 0
    # Asking for more traces samples only the missing ones and keeps the old ones.
    assert _generate(tiny, store, 3)["sampled"] == 3
    grown = store.get(_key(store, "go east"))
    assert grown.token_ids[:2] == kept.token_ids and len(grown) == 3


def test_interrupted_run_resumes_without_duplicates(tiny, store, monkeypatch):
    calls = {"n": 0}
    real = traces_mod.sample_traces

    def dies_on_third_batch(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(traces_mod, "sample_traces", dies_on_third_batch)
    with pytest.raises(KeyboardInterrupt):
        _generate(tiny, store, 2)  # one batch per prompt: "go east" x2, "steer to SE" x2, ...
    monkeypatch.setattr(traces_mod, "sample_traces", real)
    assert [e["prompt"] for e in store.entries()] and len(store.entries()) == 2
    resumed = _generate(tiny, store, 2)
    assert resumed == {"prompts": 3, "reused": 2, "sampled": 2, "corrupt": 0}
    assert all(len(store.get(_key(store, p))) == 2 for p in PROMPTS)


def test_same_seed_same_traces_other_seed_other_key(tiny, tmp_path):
    a = TraceStore(tmp_path / "a", engine=tiny.identity)
    b = TraceStore(tmp_path / "b", engine=tiny.identity)
    _generate(tiny, a, 2)
    _generate(tiny, b, 2)
    assert a.get(_key(a, "go east")).token_ids == b.get(_key(b, "go east")).token_ids
    _generate(tiny, a, 2, seed=1)
    assert a.get(_key(a, "go east", seed=1)).token_ids != a.get(_key(a, "go east")).token_ids


def test_traces_do_not_depend_on_the_prompts_sharing_a_batch(tiny, tmp_path):
    together = TraceStore(tmp_path / "together", engine=tiny.identity)
    apart = TraceStore(tmp_path / "apart", engine=tiny.identity)
    generate_traces(tiny, together, PROMPTS, k=3, sampling=SHORT, progress=False, batch_size=16)
    for prompt in reversed(PROMPTS):  # other prompts, other order, one at a time
        generate_traces(tiny, apart, [prompt], k=3, sampling=SHORT, progress=False, batch_size=16)
    for prompt in PROMPTS:
        a, b = together.get(_key(together, prompt)), apart.get(_key(apart, prompt))
        assert a.texts == b.texts and a.token_ids == b.token_ids
    # a row's draws are its own: the same prompt and seed give the same trace in any batch
    alone = sample_traces(tiny, ["stop"], sampling=SHORT, seeds=[trace_seed(0, "stop", 1)])
    assert alone == [together.get(_key(together, "stop")).token_ids[1]]


@pytest.mark.parametrize("temperature, top_p, top_k", [(0.6, 0.95, 20), (1.0, 1.0, 5),
                                                       (0.3, 0.5, 50), (0.6, 0.95, 1)])
def test_sampling_on_the_top_k_candidates_picks_what_the_full_warpers_pick(temperature, top_p,
                                                                          top_k):
    import torch

    sampler = traces_mod.RowSampler(SamplingConfig(temperature=temperature, top_p=top_p,
                                                    top_k=top_k, max_new_tokens=1),
                                     seeds=list(range(6)), device="cpu")
    gen = torch.Generator().manual_seed(top_k)
    for scale in (0.5, 2.0, 8.0):
        scores = torch.randn(6, 50_000, generator=gen) * scale
        for _ in range(20):
            u = torch.rand(6, 1, generator=gen, dtype=torch.float64)
            fast = sampler.pick_among_top_k(scores, u)
            assert fast is not None and torch.equal(fast, sampler.pick_full(None, scores, u))
    # ties at the top-k boundary or among the candidates: the full warpers decide
    tied = torch.randn(6, 50_000, generator=gen)
    tied[:, :top_k + 1] = 9.0
    u = torch.rand(6, 1, generator=gen, dtype=torch.float64)
    assert sampler.pick_among_top_k(tied, u) is None
    sampler.uniforms, sampler.step = u.T, 0
    out = sampler(None, tied)
    assert torch.equal(out.isfinite().nonzero()[:, 1:], sampler.pick_full(None, tied, u))


def test_mixed_prompts_share_calls_by_length_and_every_entry_is_written(tiny, store,
                                                                       monkeypatch):
    prompts = ["go east", "go west", "head north now", "stop", "steer to SE"]
    widths = {p: len(tiny.prompt_ids(p)) for p in prompts}
    calls = []
    real = traces_mod.sample_traces

    def record(engine, batch, **kwargs):
        calls.append(batch)
        return real(engine, batch, **kwargs)

    monkeypatch.setattr(traces_mod, "sample_traces", record)
    stats = generate_traces(tiny, store, prompts, k=1, sampling=SHORT, progress=False,
                            batch_size=16, mix_prompts=True)
    assert stats["sampled"] == 5 and len(calls) == len(set(widths.values())) < 5
    assert all(len({widths[p] for p in batch}) == 1 for batch in calls)
    assert all(len(store.get(_key(store, p))) == 1 for p in prompts)


def test_regenerated_entry_reproduces_the_original(tiny, store):
    _generate(tiny, store, 3)
    original = store.get(_key(store, "steer to SE"))
    store.path(_key(store, "steer to SE")).write_text("{}")
    again = generate_traces(tiny, store, ["steer to SE", "a new prompt"], k=3, sampling=SHORT,
                            progress=False, batch_size=2)
    assert again["corrupt"] == 1
    regenerated = store.get(_key(store, "steer to SE"))
    assert regenerated.texts == original.texts and regenerated.token_ids == original.token_ids


def test_corrupt_entry_is_detected_and_regenerated(tiny, store):
    _generate(tiny, store, 2)
    path = store.path(_key(store, "stop"))
    entry = json.loads(path.read_text())
    entry["traces"][0]["token_ids"][0] += 1
    path.write_text(json.dumps(entry))
    with pytest.raises(CorruptTraceError, match="fails its checksum"):
        store.get(_key(store, "stop"))
    store.path(_key(store, "go east")).write_text('{"key": ')  # a torn write
    with pytest.raises(CorruptTraceError, match="unreadable"):
        store.get(_key(store, "go east"))
    assert sum(not e["ok"] for e in store.entries()) == 2
    again = _generate(tiny, store, 2)
    assert again["corrupt"] == 2 and again["sampled"] == 4
    assert all(e["ok"] for e in store.entries())


def test_store_of_another_engine_or_wrapper_is_refused(tiny, store):
    with pytest.raises(ValueError, match="written by engine 'tiny'.*point traces_dir"):
        TraceStore(store.root, engine={**tiny.identity, "name": "smollm2"})
    with pytest.raises(ValueError, match="under wrapper 'mc-v1'"):
        TraceStore(store.root, engine=tiny.identity, wrapper_version="mc-v2")


def test_traces_stop_at_end_of_text_and_form_programs(tiny, store):
    ids = sample_traces(tiny, ["go east"] * 4, sampling=SHORT, seeds=[3, 4, 5, 6])
    stops = {tiny.tokenizer.eos_token_id, tiny.tokenizer.pad_token_id}
    assert all(len(t) <= 12 and not stops & set(t) for t in ids)
    assert len({tuple(t) for t in ids}) > 1  # each row from its own seed
    assert sample_traces(tiny, ["go east"], sampling=SamplingConfig(max_new_tokens=0),
                         seeds=[0]) == [[]]
    with pytest.raises(ValueError, match="2 seeds for 1 prompts"):
        sample_traces(tiny, ["go east"], sampling=SHORT, seeds=[0, 1])
    _generate(tiny, store, 2)
    programs = programs_for(tiny, store.get(_key(store, "go east")))
    prompt = tiny.prompt_ids("go east")
    assert all(p[: len(prompt)] == prompt for p in programs)


def test_cli_lists_shows_and_verifies(tiny, store):
    _generate(tiny, store, 2)

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "compass_rl.language.traces", *args, str(store.root)],
                              capture_output=True, text=True, cwd=ROOT, timeout=120)

    listing = cli("list")
    assert listing.returncode == 0 and "3 entries" in listing.stdout and "'go east'" in listing.stdout
    shown = cli("show", "--prompt", "go east")
    assert shown.stdout.count("-- trace") == 2
    assert cli("verify").returncode == 0
    next((store.root / "entries").glob("*.json")).write_text("{}")
    bad = cli("verify")
    assert bad.returncode == 1 and "1 corrupt" in bad.stdout


@pytest.mark.parametrize("kwargs, message", [
    ({"classes": ["poetry"]}, "unknown corpus class 'poetry'"),
    ({"classes": ["vague"]}, "test-only"),
    ({"per_class": 0}, "per_class=0"),
    ({"text": ["go east", " "]}, "empty command"),
])
def test_bad_prompt_selection(kwargs, message):
    with pytest.raises(ValueError, match=message):
        select_prompts(**kwargs)


def test_selection_is_seeded_and_per_class():
    picked = select_prompts(per_class=2, seed=0)
    assert len(picked) == 14 and picked == select_prompts(per_class=2, seed=0)
    assert select_prompts(text="go east") == ["go east"]


@pytest.mark.parametrize("kwargs, message", [
    ({"temperature": 0.0}, "temperature"), ({"top_p": 1.5}, "top_p"), ({"top_k": 0}, "top_k"),
    ({"max_new_tokens": -1}, "max_new_tokens"),
])
def test_bad_sampling(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SamplingConfig(**kwargs)


def test_generate_traces_recipe_resumes(tmp_path):
    args = [sys.executable, "recipes/generate_traces.py", "engine=tiny", "k=2",
            "prompts.per_class=1", "sampling.max_new_tokens=8", f"traces_dir={tmp_path}",
            "progress=false"]
    first = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    assert json.loads(first.stdout.strip().splitlines()[-1])["sampled"] == 14
    second = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert json.loads(second.stdout.strip().splitlines()[-1])["reused"] == 7
    bad = subprocess.run([*args[:2], "engine=hf"], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert bad.returncode != 0 and "engine.source=" in bad.stderr
