"""The bounded prefix cache: programs encoded on demand, least recently read evicted, the
same z as storing every program."""

import dataclasses

import pytest
import torch

from compass_rl.language.engines import engine_config, make_engine
from compass_rl.modules import prefix_cache
from compass_rl.modules.reasoner import LMReasoner


@pytest.fixture(scope="module")
def tiny():
    return make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))


def _programs(engine, n):
    gen = torch.Generator().manual_seed(0)
    return [engine.prompt_ids(["go east", "stop", "head north"][k % 3])
            + torch.randint(250, (k % 7,), generator=gen).tolist() for k in range(n)]


def _reasoner(engine, programs, budget_slots=None):
    reasoner = LMReasoner(engine=engine, chunk_size=3)
    if budget_slots is None:
        reasoner.set_programs(programs)
    else:
        probe = LMReasoner(engine=engine)
        probe.set_programs(programs[:1])
        longest = max(len(p) for p in programs)
        slot = probe.prefix.nbytes * longest // len(programs[0])
        reasoner.set_programs(programs, budget_bytes=slot * budget_slots + slot // 2)
    return reasoner


def test_bounded_cache_gives_the_same_z_and_evicts_least_recent(tiny):
    programs = _programs(tiny, 12)
    full = _reasoner(tiny, programs)
    bounded = _reasoner(tiny, programs, budget_slots=4)
    assert full.cache.plan.slots == 12 and bounded.cache.plan.slots == 4
    assert bounded.cache.encoded == 0 and bounded.cache.resident == 0
    gen = torch.Generator().manual_seed(3)
    for step in range(6):
        index = torch.randint(12, (4,), generator=gen)
        f = torch.randn(4, tiny.hidden_size, generator=gen) * 0.2
        torch.testing.assert_close(bounded.step(f, index), full.step(f, index), atol=1e-5,
                                   rtol=1e-5)
        assert bounded.cache.resident <= 4
    assert bounded.cache.encoded > 4  # programs were evicted and encoded again
    # least recently read goes first: read 0..3, then 0 again, then 4 -> 1 is evicted
    fresh = _reasoner(tiny, programs, budget_slots=4)
    f = torch.zeros(1, tiny.hidden_size)
    for p in (0, 1, 2, 3, 0, 4):
        fresh.step(f, torch.tensor([p]))
    assert set(fresh.cache._slot_of) == {0, 2, 3, 4}


def test_a_step_reading_more_programs_than_slots_is_refused(tiny):
    bounded = _reasoner(tiny, _programs(tiny, 8), budget_slots=2)
    with pytest.raises(ValueError, match="reads 3 distinct programs .* holds 2"):
        bounded.step(torch.zeros(3, tiny.hidden_size), torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="holds no program"):
        LMReasoner(engine=tiny).set_programs(_programs(tiny, 2), budget_bytes=10)


def test_storing_every_program_beyond_the_device_memory_is_refused(tiny, monkeypatch):
    monkeypatch.setattr(prefix_cache, "device_memory", lambda device: 1000)
    with pytest.raises(ValueError, match="set traces.cache_gb"):
        LMReasoner(engine=tiny).set_programs(_programs(tiny, 4))


def test_memory_plan_counts_programs_tokens_layers_and_bytes(tiny):
    programs = _programs(tiny, 5)
    plan = _reasoner(tiny, programs, budget_slots=2).cache.plan
    longest = max(len(p) for p in programs)
    kv = tiny.model.config.num_key_value_heads * tiny.model.config.head_dim
    assert (plan.programs, plan.tokens, plan.layers, plan.slots) == (5, longest, tiny.ell, 2)
    assert plan.slot_bytes == 2 * tiny.ell * longest * kv * 4  # keys + values, float32
    assert plan.rest_bytes == 2 * tiny.ell * kv * 4  # the kept rest token: one per layer
    assert plan.all_bytes == 5 * (plan.slot_bytes + plan.rest_bytes)
    assert "5 programs" in plan.describe() and "2 slots" in plan.describe()


def test_an_extended_cache_encodes_only_the_new_programs_and_gives_the_same_z(tiny):
    """ProgramCache.extended (a policy in flight taking a new command's programs) copies the
    stored programs and runs only the new ones through the LM."""
    programs = _programs(tiny, 8)
    old = _reasoner(tiny, programs[:5])
    seen = []
    encode = old.cache._encode
    old.cache._encode = lambda batch: seen.append(len(batch)) or encode(batch)
    old.cache = old.cache.extended(programs)
    full = _reasoner(tiny, programs)
    assert sum(seen) == 3 + 1  # the 3 new programs, and the slot probe (the longest, new)
    index = torch.arange(8)
    f = torch.randn(8, tiny.hidden_size, generator=torch.Generator().manual_seed(1)) * 0.2
    torch.testing.assert_close(old.step(f, index), full.step(f, index), atol=1e-5, rtol=1e-5)


def test_a_kept_cache_is_read_back_by_the_next_reasoner_and_gives_the_same_z(tiny, tmp_path):
    """set_programs(store_dir=): the first reasoner encodes and keeps its programs, the next
    one of the same engine and programs reads them (encoding only the slot probe); other
    programs get another file; an unreadable file is encoded and written again."""
    programs = _programs(tiny, 9)
    first = LMReasoner(engine=tiny, chunk_size=3)
    first.set_programs(programs, store_dir=tmp_path)
    (kept,) = tmp_path.glob("*.pt")
    assert kept.name == first.store_name(programs) and first.cache.encoded == 9
    second = LMReasoner(engine=tiny, chunk_size=3)
    seen = []
    encode = second.encode
    second.encode = lambda batch: seen.append(len(batch)) or encode(batch)
    second.set_programs(programs, store_dir=tmp_path)
    assert seen == [1] and second.cache.encoded == 0  # the probe alone ran through the LM
    index = torch.tensor([0, 4, 8, 4])
    f = torch.randn(4, tiny.hidden_size, generator=torch.Generator().manual_seed(2)) * 0.2
    assert torch.equal(second.step(f, index), first.step(f, index))
    assert first.store_name(programs[:8]) != kept.name
    assert LMReasoner(engine=tiny, chunk_size=4).store_name(programs) != kept.name
    kept.write_bytes(b"not a cache")
    third = LMReasoner(engine=tiny, chunk_size=3)
    third.set_programs(programs, store_dir=tmp_path)
    assert third.cache.encoded == 9 and torch.equal(third.step(f, index), first.step(f, index))
    assert torch.load(kept, weights_only=True)["lengths"].tolist() == [len(p) for p in programs]
