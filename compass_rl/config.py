"""Typed configuration of the flocking environment, its commands and the expert.

Every dataclass validates itself on construction and raises a one-line
``ValueError`` that names the parameter, the value and the allowed range, so a bad
input never reaches a simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Sequence

from compass_rl.language.corpus import Prompt, build_corpus
from compass_rl.language.headings import CRUISE_SPEED, check_command_text, lookup_command, wrap_heading


def _whole(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check(ok: bool, name: str, value, allowed: str) -> None:
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid: {name} must be {allowed}")


#: The paper's communication radius r_c [m]: the env's, the backbones' and the metrics' default.
COMM_RADIUS = 4.0


@dataclass(frozen=True)
class EnvConfig:
    """Physical and communication parameters of the language-flocking env.

    Attributes:
        n_agents: robots per fleet ``N``.
        batch_size: fleets simulated in parallel ``B``.
        dt: control period in seconds (paper: 0.1 s, 10 Hz).
        a_max: acceleration norm limit in m/s^2; actions are norm-clipped to it. 5 m/s^2
            lets the expert cancel the largest initial velocity offset (7 m/s) in ~1.5 s.
        r_c: communication radius in metres (paper: 4 m); 0 disables communication.
        density: initial robots per m^2 (paper: 0.25); the initial disk has radius
            ``sqrt(N / (pi * density))``, i.e. ``sqrt(4N/pi)`` at 0.25.
        init_speed: initial velocity components are uniform in ``[-init_speed, init_speed]``.
        max_steps: episode length in control steps before ``truncated``; ``None``: never.
        neighbor_mode: ``"dense"`` (N x N distances), ``"sparse"`` (cell lists, O(N k)
            memory) or ``"auto"`` (sparse from ``sparse_from`` robots on).
        sparse_from: the N at which ``"auto"`` switches to cell lists.
        seed: base seed; fleet ``b`` in its ``e``-th episode is seeded by ``(seed, b, e)``.
        device: torch device of the simulation.
    """

    n_agents: int = 64
    batch_size: int = 1
    dt: float = 0.1
    a_max: float = 5.0
    r_c: float = COMM_RADIUS
    density: float = 0.25
    init_speed: float = 5.0
    max_steps: int | None = None
    neighbor_mode: str = "auto"
    sparse_from: int = 256
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self):
        _check(_whole(self.n_agents) and self.n_agents > 0, "n_agents", self.n_agents,
               "an integer >= 1")
        _check(_whole(self.batch_size) and self.batch_size > 0, "batch_size",
               self.batch_size, "an integer >= 1")
        _check(math.isfinite(self.dt) and self.dt > 0, "dt", self.dt, "a finite number > 0 (s)")
        _check(math.isfinite(self.a_max) and self.a_max > 0, "a_max", self.a_max,
               "a finite number > 0 (m/s^2)")
        _check(math.isfinite(self.r_c) and self.r_c >= 0, "r_c", self.r_c,
               "a finite number >= 0 (m)")
        _check(math.isfinite(self.density) and self.density > 0, "density", self.density,
               "a finite number > 0 (robots per m^2)")
        _check(math.isfinite(self.init_speed) and self.init_speed >= 0, "init_speed",
               self.init_speed, "a finite number >= 0 (m/s)")
        _check(self.max_steps is None or (isinstance(self.max_steps, int) and self.max_steps > 0),
               "max_steps", self.max_steps, "None or an integer >= 1")
        _check(self.neighbor_mode in ("auto", "dense", "sparse"), "neighbor_mode",
               self.neighbor_mode, "one of 'auto', 'dense', 'sparse'")
        _check(isinstance(self.sparse_from, int) and self.sparse_from > 0, "sparse_from",
               self.sparse_from, "an integer >= 1")

    @property
    def init_radius(self) -> float:
        """Radius of the initial disk, ``sqrt(N / (pi * density))``."""
        return math.sqrt(self.n_agents / (math.pi * self.density))

    @property
    def use_sparse(self) -> bool:
        """Whether neighbour queries use cell lists rather than N x N distances."""
        if self.neighbor_mode == "auto":
            return self.n_agents >= self.sparse_from
        return self.neighbor_mode == "sparse"


@dataclass(frozen=True)
class Command:
    """One operator command with its human-decoded ground truth.

    Attributes:
        text: the operator's words, e.g. ``"go east"``; at most
            :data:`compass_rl.language.headings.MAX_COMMAND_CHARS` characters.
        heading: ground-truth heading in degrees (aeronautical), stored wrapped into
            ``[0, 360)`` (400 is kept as 40); ``None`` only for stop.
        speed: target speed in m/s (5 for directions, 0 for stop).
        prompt_index: index into the command corpus, one int for every robot or one per
            robot (tiled over the fleet); -1 when the prompt is not in the corpus.
    """

    text: str
    heading: float | None
    speed: float = CRUISE_SPEED
    prompt_index: int | tuple[int, ...] = -1

    def __post_init__(self):
        _check(math.isfinite(self.speed) and self.speed >= 0, "speed", self.speed,
               "a finite number >= 0 (m/s)")
        if self.heading is None:
            _check(self.speed == 0, "heading", None,
                   "given (degrees, North 0, East 90) for a command with speed > 0")
        else:
            _check(math.isfinite(self.heading), "heading", self.heading, "a finite number (deg)")
            object.__setattr__(self, "heading", wrap_heading(self.heading))
        check_command_text(self.text)

    @classmethod
    def from_text(cls, text: str, *, heading: float | None = None, speed: float | None = None,
                  prompt_index: int | Sequence[int] = -1) -> "Command":
        """Build a command, reading its ground truth from ``text`` unless ``heading`` is given.

        A corpus prompt (exact text) takes its human-decoded heading, speed and corpus
        index; other text is read by :func:`compass_rl.language.headings.lookup_command`.

        Raises:
            ValueError: ``text`` is too long, or ``heading`` is ``None`` and ``text`` is not
                a corpus prompt and has no heading, or an ambiguous one (see
                :func:`compass_rl.language.headings.lookup_command`).
        """
        prompt = build_corpus().find(text)
        if prompt is not None and prompt_index == -1:
            prompt_index = prompt.index
        if heading is None and prompt is not None:
            heading, default_speed = prompt.heading, prompt.speed
        elif heading is None:
            heading, default_speed = lookup_command(text)
        else:
            default_speed = CRUISE_SPEED
        index = prompt_index if isinstance(prompt_index, int) else tuple(prompt_index)
        return cls(text=text, heading=heading,
                   speed=default_speed if speed is None else float(speed), prompt_index=index)

    @property
    def heading_or_zero(self) -> float:
        """Heading used for the target velocity (irrelevant when speed is 0)."""
        return 0.0 if self.heading is None else float(self.heading)


@dataclass(frozen=True)
class CommandSchedule:
    """Piecewise-constant commands over an episode, e.g. "east" for 15 s, then "stop".

    Attributes:
        commands: the commands in order.
        starts: start time in seconds of each command; the first must be 0.
    """

    commands: tuple[Command, ...]
    starts: tuple[float, ...] = field(default=(0.0,))

    def __post_init__(self):
        _check(len(self.commands) >= 1, "commands", self.commands, "at least one Command")
        _check(len(self.starts) == len(self.commands), "starts", self.starts,
               f"one start time per command ({len(self.commands)})")
        _check(self.starts[0] == 0, "starts", self.starts, "a tuple starting at 0")
        _check(all(b > a for a, b in zip(self.starts, self.starts[1:])), "starts", self.starts,
               "strictly increasing")

    @classmethod
    def constant(cls, command: Command) -> "CommandSchedule":
        """A schedule holding one command for the whole episode."""
        return cls(commands=(command,), starts=(0.0,))

    def at(self, t: float) -> Command:
        """The command active at time ``t`` (seconds)."""
        active = self.commands[0]
        for start, command in zip(self.starts, self.commands):
            if t + 1e-9 >= start:
                active = command
        return active


def command_for(prompt: Prompt, partners: tuple[Prompt, ...] = ()) -> CommandSchedule:
    """The env schedule that commands ``prompt`` with its ground truth; with ``partners``
    (prompts of the same command), robot i reads phrasing i mod (1 + len(partners)), the
    first being ``prompt``."""
    index = prompt.index if not partners else tuple(p.index for p in (prompt, *partners))
    return CommandSchedule.constant(Command(text=prompt.text, heading=prompt.heading,
                                            speed=prompt.speed, prompt_index=index))


@dataclass(frozen=True)
class ExpertConfig:
    """Gains of the centralised potential-field expert (see :mod:`compass_rl.expert`).

    Attributes:
        k_align: s^-1, pulls each velocity to the fleet mean: fast consensus (1 s time
            constant) so the random initial velocities do not tear the fleet apart.
        k_track: s^-1, pulls each velocity to the commanded one. It is the only term that
            moves the centre of mass (the other three sum to zero over the fleet), so the
            COM velocity converges to the command exactly, as ``exp(-k_track t)``.
        k_cohesion: m/s^2, spring toward the centroid, divided by the nominal fleet radius
            so the inward pull at the rim is ``k_cohesion`` for every N: it gathers robots
            the initial velocities scattered without crushing large fleets. Stronger pulls
            (0.5) kept 1024-robot fleets creeping inward at > 0.05 m/s long after "stop".
        k_repulsion: m/s^2, peak push between two robots closer than ``d_repulsion``;
            stiff enough that the settled lattice holds against cohesion (NN distance
            ~1.6-2.5 m from N = 1024 to 8).
        d_repulsion: m, repulsion range; below r_c so neighbours stay in range. The push
            ``k (1 - d/d_rep)^2`` and its slope vanish at the cut-off, so robots come to
            rest without chattering across it.
        density: robots per m^2 that sets the nominal radius ``sqrt(N / (pi density))``.
        cohesion_radius: m; when > 0, only robots with a neighbour within this radius feel
            the cohesion pull. A robot with no neighbour sees nothing of where the fleet is,
            so a neighbour-only student cannot learn that pull and learns a bias instead (at
            r_c, isolated oracle students drifted 0.1-0.3 m/s off the fleet). 0: every robot
            (the paper's expert).
        local_radius: m; when > 0, the mean velocity and centroid of the alignment and
            cohesion terms are each robot's neighbours' within this radius instead of the
            fleet's, and a robot with no neighbour gets neither term. At the student's r_c
            every term is then observable to a neighbour-only policy. 0: the whole fleet
            (the paper's centralised expert).
    """

    k_align: float = 1.0
    k_track: float = 1.0
    k_cohesion: float = 0.25
    k_repulsion: float = 6.0
    d_repulsion: float = 3.0
    density: float = 0.25
    cohesion_radius: float = 0.0
    local_radius: float = 0.0

    def __post_init__(self):
        for name in ("k_align", "k_track", "k_cohesion", "k_repulsion", "cohesion_radius",
                     "local_radius"):
            value = getattr(self, name)
            _check(math.isfinite(value) and value >= 0, name, value, "a finite number >= 0")
        _check(math.isfinite(self.d_repulsion) and self.d_repulsion > 0, "d_repulsion",
               self.d_repulsion, "a finite number > 0 (m)")
        _check(math.isfinite(self.density) and self.density > 0, "density", self.density,
               "a finite number > 0")


def dataclass_from_mapping(cls, mapping) -> object:
    """Build dataclass ``cls`` from a mapping (e.g. a hydra node), rejecting unknown keys."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(mapping) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}: allowed are {sorted(names)}")
    return cls(**dict(mapping))


#: How z enters the backbone: ``latent`` (the paper: z into the backbone's input MLP) |
#: ``command`` (the reader variant: z → the reader's estimate of the commanded velocity).
CONTEXTS = ("latent", "command")


@dataclass(frozen=True)
class GoalConfig:
    """The learned goal token g, at which z is read.

    Attributes:
        tokens: learned tokens after f in every reasoning step; z is read at the last, g
            (1: the paper's single goal token; m > 1 adds m - 1 learned positions).
        init: text whose last token's embedding g starts at (``""``: a random direction at
            the scale of the LM's tokens, drawn from the run's seed).
        deep: g also learns one vector per LM layer after the first, added to its residual
            stream before that layer in units of that state's root-mean-square (deep prompt
            tuning; the LM stays frozen). False: the paper's g, at the input only.
    """

    tokens: int = 1
    init: str = ""
    deep: bool = False

    def __post_init__(self):
        _check(_whole(self.tokens) and self.tokens >= 1, "model.goal.tokens", self.tokens,
               "a whole number >= 1")


@dataclass(frozen=True)
class FeedbackConfig:
    """The feedback adapter ψ: f = rest + ψ(π).

    Attributes:
        hidden: width of ψ's hidden layer.
        rest: text whose last token's embedding f rests at (``""``: f rests at 0, the
            paper's ψ; f = 0 is a singular point of the LM's RMSNorm).
    """

    hidden: int = 256
    rest: str = "."

    def __post_init__(self):
        _check(_whole(self.hidden) and self.hidden >= 1, "model.feedback.hidden", self.hidden,
               "a whole number >= 1")


@dataclass(frozen=True)
class ReaderConfig:
    """The command reader: z → the commanded velocity (the auxiliary head, and the reader
    variant's context).

    Attributes:
        hidden: width of its hidden layer (0: a linear reader).
        anchors: 0 (regress the command) | K (a softmax mix of K headings 360/K apart and
            stop; 16 resolves Clock's 30° steps).
    """

    hidden: int = 256
    anchors: int = 16

    def __post_init__(self):
        _check(_whole(self.hidden) and self.hidden >= 0, "model.reader.hidden", self.hidden,
               "a whole number >= 0 (0: a linear reader)")
        _check(_whole(self.anchors) and self.anchors >= 0, "model.reader.anchors",
               self.anchors, "a whole number >= 0")


@dataclass(frozen=True)
class ModelConfig:
    """The COMPASS policy around its backbone: how z is read and enters the backbone, and
    how the backbone's tokens come back as f (``model=`` group, recipes/config/model/).

    Attributes:
        context: how z enters the backbone, one of :data:`CONTEXTS`.
        goal: the goal token g (:class:`GoalConfig`).
        feedback: ψ (:class:`FeedbackConfig`).
        reader: the command reader (:class:`ReaderConfig`).
    """

    context: str = "latent"
    goal: GoalConfig = field(default_factory=GoalConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    reader: ReaderConfig = field(default_factory=ReaderConfig)

    def __post_init__(self):
        _check(self.context in CONTEXTS, "model.context", self.context,
               f"one of {list(CONTEXTS)}")

    @classmethod
    def from_mapping(cls, mapping) -> "ModelConfig":
        """From a run config's ``model`` node (unknown keys refused)."""
        parts = {"goal": GoalConfig, "feedback": FeedbackConfig, "reader": ReaderConfig}
        values = dict(mapping)
        nested = {k: dataclass_from_mapping(parts[k], values.pop(k)) for k in parts if k in values}
        return dataclass_from_mapping(cls, {**values, **nested})
