"""The command corpus: the paper's table, ground truth, splits and the wrapper."""

import pytest

from compass_rl.config import Command
from compass_rl.envs.builders import make_schedule
from compass_rl.language.headings import MAX_COMMAND_CHARS
from compass_rl.language.corpus import (CLASS_SPECS, ROSE8, ROSE16, WRAPPER_VERSION, build_corpus,
                               wrap_prompt)

# Class -> (prompts, surfaces, templates), from the paper's Table "Training and Evaluation Corpus".
PAPER_TABLE = {
    "plain": (1920, 64, 30), "abbreviation": (1920, 64, 30), "opposite": (1920, 64, 30),
    "map": (1920, 64, 30), "clock": (1920, 64, 30), "numeric": (5760, 720, 8),
    "hold": (21, 21, 1), "vague": (384, 48, 8), "secondary": (192, 24, 8),
}


@pytest.fixture(scope="module")
def corpus():
    return build_corpus()


@pytest.mark.parametrize("klass", sorted(CLASS_SPECS))
def test_counts_match_the_paper(corpus, klass):
    prompts = corpus.by_class(klass)
    n, surfaces, templates = PAPER_TABLE[klass]
    assert len(prompts) == n
    assert len({p.surface for p in prompts}) == surfaces
    assert len({p.template for p in prompts}) == templates
    assert len({p.text for p in prompts}) == n  # no duplicate prompt


@pytest.mark.parametrize("klass", sorted(CLASS_SPECS))
def test_split_fractions_and_heldout_templates(corpus, klass):
    prompts = corpus.by_class(klass)
    fractions = CLASS_SPECS[klass].fractions
    for split, frac in zip(("train", "val", "test"), fractions):
        share = sum(p.split == split for p in prompts) / len(prompts)
        assert share == pytest.approx(frac, abs=0.03)
    held = {p.template for p in prompts if p.heldout_template}
    seen = {p.template for p in prompts if p.split in ("train", "val")}
    assert not held & seen
    assert all(p.split == "test" for p in prompts if p.heldout_template)
    if CLASS_SPECS[klass].heldout_templates and fractions[0] > 0:
        # test holds both in-training and held-out templates, so both can be reported
        assert any(p.split == "test" and not p.heldout_template for p in prompts)
        assert held


def test_numeric_test_bearings_are_never_trained(corpus):
    numeric = corpus.by_class("numeric")
    trained = {p.heading for p in numeric if p.split == "train"}
    tested = {p.heading for p in numeric if p.split == "test" and not p.heldout_template}
    assert tested and not trained & tested
    assert sorted({p.heading for p in numeric}) == [k / 2 for k in range(720)]


def test_splits_are_deterministic_and_seeded():
    a, b, c = build_corpus(0), build_corpus.__wrapped__(0), build_corpus(1)
    assert [p.split for p in a.prompts] == [p.split for p in b.prompts]
    assert [p.split for p in a.prompts] != [p.split for p in c.prompts]
    assert [p.text for p in a.prompts] == [p.text for p in c.prompts]  # indices are stable


@pytest.mark.parametrize("text, heading, speed", [
    ("go North", 0.0, 5.0), ("go the opposite of South", 0.0, 5.0),
    ("fly the opposite of East", 270.0, 5.0), ("head toward the top of the map", 0.0, 5.0),
    ("go toward the right side of the map", 90.0, 5.0),
    ("go toward half past four o'clock", 135.0, 5.0), ("travel 123.5", 123.5, 5.0),
    ("go where Santa Claus lives", 0.0, 5.0), ("go toward the sunset", 270.0, 5.0),
    ("navigate North-northeast", 22.5, 5.0), ("go WSW", 247.5, 5.0), ("halt", None, 0.0),
    ("go SE", 135.0, 5.0),
])
def test_ground_truth(corpus, text, heading, speed):
    prompt = corpus.find(text)
    assert prompt is not None, text
    assert (prompt.heading, prompt.speed) == (heading, speed)


def test_every_rose_class_covers_the_eight_directions_evenly(corpus):
    for klass in ("plain", "abbreviation", "opposite", "map", "clock", "vague"):
        headings = [p.heading for p in corpus.by_class(klass)]
        assert {h: headings.count(h) for h in set(headings)} == {
            45.0 * k: len(headings) // 8 for k in range(8)}


def test_command_from_text_uses_the_corpus(corpus):
    cmd = Command.from_text("fly the opposite of South")
    assert cmd.heading == 0.0 and corpus[cmd.prompt_index].text == "fly the opposite of South"
    assert Command.from_text("stop").speed == 0.0


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_every_corpus_prompt_is_flown_with_its_ground_truth(corpus, split):
    """Corpus prompts are exempt from the free-text refusals (two directions in "north by
    northeast", a negation in "do not move"): each takes its own heading, speed and index."""
    prompts = corpus.select(split=split)
    assert prompts
    for p in prompts:
        assert len(p.text) <= MAX_COMMAND_CHARS, p.text
        cmd = make_schedule(command=p.text).commands[0]
        assert (cmd.heading, cmd.speed, cmd.prompt_index) == (p.heading, p.speed, p.index), p.text


def test_wrapper_lists_options_without_the_bearing_convention():
    text = wrap_prompt("go east")
    assert '"go east"' in text and all(d in text for d in ROSE8) and "Stop" in text
    for leak in ("degree", "clockwise", "0°", "90", "bearing", "North is"):
        assert leak not in text
    assert all(d in wrap_prompt("go east", rose=16) for d in ROSE16)
    assert "North-northeast" not in text
    assert WRAPPER_VERSION
    with pytest.raises(ValueError, match="rose=12 is invalid"):
        wrap_prompt("go", rose=12)


def test_unknown_class_and_split(corpus):
    with pytest.raises(ValueError, match="unknown corpus class 'poetry'"):
        corpus.by_class("poetry")
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        corpus.select(split="dev")
