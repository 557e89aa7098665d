"""The command corpus of the paper's Table "Training and Evaluation Corpus".

Each prompt is a *surface* (style and direction, e.g. "North", "the opposite of South")
placed into a *template* (e.g. "go {surface}") and carries its human-decoded ground
truth: an aeronautical heading in degrees and a speed (5 m/s, 0 for Hold). Splits are
deterministic and seeded; in every templated class a part of the templates is held out
entirely (test only), so evaluation can report in-training and held-out templates apart.

Examples:
    >>> corpus = build_corpus()
    >>> len(corpus.by_class("plain")), corpus.counts()["numeric"]
    (1920, 5760)
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from functools import lru_cache

from compass_rl.language.headings import CRUISE_SPEED

ROSE8 = ("North", "Northeast", "East", "Southeast", "South", "Southwest", "West", "Northwest")
ROSE8_HEADINGS = {name: 45.0 * k for k, name in enumerate(ROSE8)}
ROSE16 = ("North", "North-northeast", "Northeast", "East-northeast", "East", "East-southeast",
          "Southeast", "South-southeast", "South", "South-southwest", "Southwest",
          "West-southwest", "West", "West-northwest", "Northwest", "North-northwest")
SPLITS = ("train", "val", "test")

# 30 movement templates shared by the five rose classes.
_ROSE_TEMPLATES = (
    "go {s}", "head {s}", "steer {s}", "fly {s}", "move {s}", "travel {s}", "proceed {s}",
    "navigate {s}", "all units go {s}", "fleet, head {s}", "everyone move {s}", "advance {s}",
    "make your way {s}", "set off {s}", "push {s}", "drift {s}", "cruise {s}", "head out {s}",
    "start moving {s}", "please go {s}", "team, fly {s}", "swarm {s}", "migrate {s}",
    "relocate {s}", "get going {s}", "go on, {s}", "we need to go {s}", "now move {s}",
    "redirect {s}", "new heading {s}")
_NUMERIC_TEMPLATES = ("travel {s}", "bearing {s}", "head {s} degrees", "steer to {s}",
                      "course {s}", "fly heading {s}", "go on bearing {s}",
                      "new heading {s} degrees")
_HELD_TEMPLATES = ("go {s}", "head {s}", "fly {s}", "all units {s}", "steer {s}",
                   "navigate {s}", "move {s}", "new heading {s}")

_PLAIN = {d: (d, d.lower(), d.upper(), f"due {d.lower()}", f"{d.lower()}ward",
              f"{d.lower()}wards", f"to the {d.lower()}", f"in the {d.lower()} direction")
          for d in ROSE8}
_ABBREV_CODE = dict(zip(ROSE8, ("N", "NE", "E", "SE", "S", "SW", "W", "NW")))
_ABBREV = {d: (c, c.lower(), f"{c}.", f"({c})", f"'{c}'", f"dir {c}", f"to {c}", f"[{c}]")
           for d, c in _ABBREV_CODE.items()}
_OPPOSITE_OF = {d: ROSE8[(k + 4) % 8] for k, d in enumerate(ROSE8)}
_OPPOSITE = {d: (f"the opposite of {o}", f"the opposite of {o.lower()}", f"opposite to {o}",
                 f"the reverse of {o}", f"away from {o}", f"the direction opposite {o}",
                 f"180 degrees from {o}", f"directly away from the {o.lower()}")
             for d, o in _OPPOSITE_OF.items()}
_MAP_SIDE = dict(zip(ROSE8, ("top", "top-right corner", "right side", "bottom-right corner",
                             "bottom", "bottom-left corner", "left side", "top-left corner")))
_MAP = {d: (f"toward the {s} of the map", f"to the {s} of the map", f"toward the map's {s}",
            f"to the {s} of the chart", f"toward the {s} of the screen", f"to the map {s}",
            f"toward the {s} of the page", f"over to the {s} of the map")
        for d, s in _MAP_SIDE.items()}
_CLOCK_WORD = dict(zip(ROSE8, ("twelve", "half past one", "three", "half past four", "six",
                               "half past seven", "nine", "half past ten")))
_CLOCK_DIGIT = dict(zip(ROSE8, ("12", "1:30", "3", "4:30", "6", "7:30", "9", "10:30")))
_CLOCK = {d: (f"toward {w} o'clock with twelve at the top", f"toward {w} o'clock",
              f"to {_CLOCK_DIGIT[d]} o'clock", f"toward the {_CLOCK_DIGIT[d]} o'clock position",
              f"toward {_CLOCK_DIGIT[d]} on a clock face with 12 up",
              f"at {w} o'clock", f"toward {w} o'clock, twelve being up",
              f"to the {w} o'clock direction")
          for d, w in _CLOCK_WORD.items()}
_HOLD = ("stop.", "stop", "halt", "hold position", "stay where you are", "freeze",
         "all units stop", "stand still", "cease movement", "come to a stop", "hold here",
         "stop moving", "stay put", "everyone halt", "full stop", "hold still",
         "do not move", "stop right there", "halt all motion", "remain stationary",
         "bring the fleet to rest")
_VAGUE = {
    "North": ("where Santa Claus lives", "toward the North Star", "toward the Arctic",
              "where the compass needle points", "toward Polaris", "toward the polar bears"),
    "Northeast": ("between the North Star and the sunrise", "toward the northern dawn",
                  "halfway between the Arctic and the rising sun", "toward the summer sunrise",
                  "between Polaris and daybreak", "toward the dawn over the Arctic"),
    "East": ("toward the sunrise", "where the sun rises", "toward dawn", "toward daybreak",
             "where the day begins", "toward the morning sun"),
    "Southeast": ("between the sunrise and the South Pole", "toward the winter sunrise",
                  "halfway between dawn and Antarctica", "toward the southern dawn",
                  "between daybreak and the penguins", "toward sunrise over the southern sea"),
    "South": ("toward Antarctica", "toward the South Pole", "where the penguins live",
              "toward the Southern Cross", "away from the North Star", "toward the equator "
              "from the Arctic"),
    "Southwest": ("between the sunset and the South Pole", "toward the winter sunset",
                  "halfway between dusk and Antarctica", "toward the southern dusk",
                  "between nightfall and the penguins", "toward sunset over the southern sea"),
    "West": ("toward the sunset", "toward dusk", "where the sun sets", "toward nightfall",
             "where the day ends", "toward the evening sun"),
    "Northwest": ("between the North Star and the sunset", "toward the summer sunset",
                  "halfway between the Arctic and dusk", "toward the northern dusk",
                  "between Polaris and nightfall", "toward the dusk over the Arctic"),
}
_SECONDARY_CODE = dict(zip(ROSE16[1::2], ("NNE", "ENE", "ESE", "SSE", "SSW", "WSW", "WNW", "NNW")))
_SECONDARY = {d: (d, c, d.lower().replace("-", " by ")) for d, c in _SECONDARY_CODE.items()}
ROSE16_HEADINGS = {name: 22.5 * k for k, name in enumerate(ROSE16)}


@dataclass(frozen=True)
class Prompt:
    """One corpus prompt with its ground truth.

    Attributes:
        index: position in the corpus (the env's ``prompt_index``).
        klass: class name (``plain``, ``abbreviation``, ``opposite``, ``map``, ``clock``,
            ``numeric``, ``hold``, ``vague``, ``secondary``).
        text: the operator's words.
        surface: the surface placed into the template.
        template: template index within the class (-1 for Hold).
        heading: ground-truth heading in degrees; ``None`` for Hold.
        speed: ground-truth speed (m/s).
        split: ``train``, ``val`` or ``test``.
        heldout_template: the template never appears in train or val.
    """

    index: int
    klass: str
    text: str
    surface: str
    template: int
    heading: float | None
    speed: float
    split: str
    heldout_template: bool


@dataclass(frozen=True)
class ClassSpec:
    """How a class is split: fractions of train / val / test and held-out templates."""

    fractions: tuple[float, float, float]
    heldout_templates: int


#: Split fractions (paper) and how many templates each class holds out entirely.
CLASS_SPECS = {
    "plain": ClassSpec((0.45, 0.10, 0.45), 6), "abbreviation": ClassSpec((0.45, 0.10, 0.45), 6),
    "opposite": ClassSpec((0.45, 0.10, 0.45), 6), "map": ClassSpec((0.45, 0.10, 0.45), 6),
    "clock": ClassSpec((0.45, 0.10, 0.45), 6), "numeric": ClassSpec((0.50, 0.10, 0.40), 2),
    "hold": ClassSpec((0.60, 0.10, 0.30), 0), "vague": ClassSpec((0.0, 0.0, 1.0), 8),
    "secondary": ClassSpec((0.0, 0.0, 1.0), 8),
}


def _surfaces(klass: str) -> list[tuple[str, float | None, str]]:
    """``(surface, heading, group)``; the group keeps the numeric split by bearing."""
    tables = {"plain": _PLAIN, "abbreviation": _ABBREV, "opposite": _OPPOSITE, "map": _MAP,
              "clock": _CLOCK, "vague": _VAGUE}
    if klass in tables:
        return [(s, ROSE8_HEADINGS[d], s) for d in ROSE8 for s in tables[klass][d]]
    if klass == "secondary":
        return [(s, ROSE16_HEADINGS[d], s) for d in ROSE16[1::2] for s in _SECONDARY[d]]
    if klass == "numeric":
        return [(f"{b / 2:.1f}", b / 2, f"{b / 2:.1f}") for b in range(720)]
    return [(s, None, s) for s in _HOLD]


def _templates(klass: str) -> tuple[str, ...]:
    if klass == "numeric":
        return _NUMERIC_TEMPLATES
    if klass in ("vague", "secondary"):
        return _HELD_TEMPLATES
    if klass == "hold":
        return ("{s}",)
    return _ROSE_TEMPLATES


def _split_counts(n: int, fractions: tuple[float, float, float]) -> tuple[int, int]:
    n_train = round(n * fractions[0])
    n_val = round(n * fractions[1])
    return n_train, n_val


class Corpus:
    """All prompts, indexed, with lookups by class, split and text.

    Build it with :func:`build_corpus`; it is immutable.
    """

    def __init__(self, prompts: tuple[Prompt, ...], seed: int):
        self.prompts = prompts
        self.seed = seed
        self._by_text = {p.text: p for p in prompts}
        self._by_lower = {p.text.lower(): p for p in prompts}

    def __len__(self) -> int:
        return len(self.prompts)

    def __getitem__(self, index: int) -> Prompt:
        return self.prompts[index]

    def by_class(self, klass: str) -> list[Prompt]:
        """The prompts of one class, in index order."""
        if klass not in CLASS_SPECS:
            raise ValueError(f"unknown corpus class {klass!r}: choose one of {sorted(CLASS_SPECS)}")
        return [p for p in self.prompts if p.klass == klass]

    def select(self, *, split: str | None = None, klass: str | None = None,
               heldout_template: bool | None = None) -> list[Prompt]:
        """Prompts matching every given filter."""
        if split is not None and split not in SPLITS:
            raise ValueError(f"unknown split {split!r}: choose one of {SPLITS}")
        pool = self.prompts if klass is None else self.by_class(klass)
        return [p for p in pool if (split is None or p.split == split)
                and (heldout_template is None or p.heldout_template == heldout_template)]

    def find(self, text: str) -> Prompt | None:
        """The prompt with exactly this text (else case-insensitively), if any."""
        text = text.strip()
        return self._by_text.get(text) or self._by_lower.get(text.lower())

    def counts(self) -> dict[str, int]:
        """Prompts per class."""
        out: dict[str, int] = {}
        for p in self.prompts:
            out[p.klass] = out.get(p.klass, 0) + 1
        return out


@lru_cache(maxsize=4)
def build_corpus(seed: int = 0) -> Corpus:
    """The full corpus with deterministic, seeded splits.

    In each class the held-out templates are drawn first (test only); the remaining
    prompts are split so that the class's overall train / val / test fractions match
    the paper. Numeric prompts are split by bearing, so test bearings are never trained.

    Args:
        seed: seed of the template hold-out and of the split.
    """
    prompts: list[Prompt] = []
    for klass, spec in CLASS_SPECS.items():
        rng = random.Random(f"{seed}:{klass}")
        templates = _templates(klass)
        heldout = set(rng.sample(range(len(templates)), spec.heldout_templates))
        rows = [(surface, heading, group, t) for surface, heading, group in _surfaces(klass)
                for t in range(len(templates))]
        n_train, n_val = _split_counts(len(rows), spec.fractions)
        # Numeric rows are split by bearing (the group), so test bearings are never trained;
        # every other class splits its in-template rows one by one.
        units = sorted({(r[2],) if klass == "numeric" else (r[0], r[3]) for r in rows
                        if r[3] not in heldout})
        rng.shuffle(units)
        size = len(templates) - len(heldout) if klass == "numeric" else 1
        unit_split = {u: ("train" if k * size < n_train else
                          "val" if k * size < n_train + n_val else "test")
                      for k, u in enumerate(units)}
        for surface, heading, group, t in rows:
            held = t in heldout
            split = "test" if held else unit_split[(group,) if klass == "numeric" else (surface, t)]
            prompts.append(Prompt(
                index=len(prompts), klass=klass, text=templates[t].format(s=surface),
                surface=surface, template=t if klass != "hold" else -1, heading=heading,
                speed=0.0 if heading is None else CRUISE_SPEED, split=split,
                heldout_template=held))
    return Corpus(tuple(prompts), seed)


#: Version of the multiple-choice wrappers; part of every thinking-trace key.
WRAPPER_VERSION = "mc-v1"


def wrap_prompt(text: str, *, rose: int = 8) -> str:
    """The fixed multiple-choice wrapper the LM reasons under.

    Lists the 8-point rose and Stop (or the 16-point rose and Stop for the zero-shot
    experiment). The bearing convention is never written into the wrapper: the LM's own
    reading of directions is what the reasoning state carries.

    Args:
        text: the operator's command.
        rose: 8 or 16 options besides Stop.
    """
    if rose not in (8, 16):
        raise ValueError(f"rose={rose!r} is invalid: rose must be 8 or 16")
    options = ", ".join((*(ROSE8 if rose == 8 else ROSE16), "Stop"))
    return (f'You are a robot in a fleet. The operator says: "{text}". '
            f"Which way should the fleet fly? Options: {options}. "
            "Think it through briefly, then answer with one option.")
