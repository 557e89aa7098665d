"""Where a training run's wall time goes: its phases, timed by :class:`PhaseClock` and
recorded in the run's summary (``metrics.json`` and the recipe's JSON line) as
``phases_s``; :func:`stage_profile` reads them back from a curriculum's run folder
(``benchmarks/train_profile.py`` prints the table)."""

from __future__ import annotations

import contextlib
import csv
import json
import time
from pathlib import Path

#: A run's phases, in order, and what each computes.
PHASES = {
    "setup": "the engine loaded, the programs' prefix cache encoded, envs and buffers built",
    "warm start": "weights taken from init_from; the reader folded, or z calibrated and g "
                  "with the reader pretrained",
    "collect": "DAgger rounds: the learner (and the LM) flying every team size",
    "update": "TBPTT gradient steps",
    "validate": "validation flights (they steer beta)",
    "figures": "the test flight drawn again alone (PNG and GIF), the training curves",
    "test flights": "the final evaluation on the held-out test flights",
    "other": "checkpoints, logging and the rest",
}
#: The one phase of a run whose summary has no ``phases_s``: all but collect and update.
UNSPLIT = "unsplit"
#: What each row of :func:`stage_profile` computes.
DESCRIPTIONS = PHASES | {UNSPLIT: "setup, warm start, validation, figures, test flights and "
                                  "checkpoints (not timed apart in this run)"}


class PhaseClock:
    """Wall seconds spent in each phase of :data:`PHASES`, summed over its repeats.

    Examples:
        >>> clock = PhaseClock()
        >>> with clock("update"):
        ...     pass
        >>> sorted(clock.seconds)
        ['update']
    """

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.started = self.last = time.perf_counter()

    @contextlib.contextmanager
    def __call__(self, phase: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._add(phase, t0)

    def lap(self, phase: str) -> None:
        """The time since the last phase ended (or the clock started) belongs to ``phase``."""
        self._add(phase, self.last)

    def _add(self, phase: str, since: float) -> None:
        if phase not in PHASES:
            raise KeyError(f"unknown phase {phase!r}: one of {list(PHASES)}")
        self.last = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + self.last - since

    def elapsed(self) -> float:
        """Seconds since the clock started."""
        return time.perf_counter() - self.started

    def phases(self) -> dict[str, float]:
        """Every phase's seconds so far, in :data:`PHASES` order, ``other`` the rest of the
        time since the clock started."""
        total = self.elapsed()
        timed = {p: round(self.seconds.get(p, 0.0), 2) for p in PHASES if p != "other"}
        return timed | {"other": round(max(total - sum(timed.values()), 0.0), 2)}


def _logged_seconds(stage_dir: Path, name: str) -> float | None:
    """The sum of a stage's per-epoch ``time/<name>`` scalar (runs without ``phases_s``)."""
    path = stage_dir / "logs" / "scalars" / "time" / f"{name}.csv"
    if not path.is_file():
        return None
    with path.open() as f:
        return sum(float(row[-1]) for row in list(csv.reader(f))[1:])


def _finished(stage_dir: Path) -> float:
    path = stage_dir / "metrics.json"
    return path.stat().st_mtime if path.is_file() else float("inf")


def stage_profile(run_dir: str | Path) -> list[dict]:
    """Per stage of a curriculum run folder (``stages.json``) or of one stage's folder
    (``metrics.json``): ``{"stage", "wall_s", "phases": {phase: seconds}}``. A stage run
    without ``phases_s`` has ``collect`` and ``update`` from its scalars and the rest under
    :data:`UNSPLIT`."""
    run_dir = Path(run_dir)
    if (run_dir / "stages.json").is_file():
        stages = [(name, run_dir / name, summary) for name, summary
                  in json.loads((run_dir / "stages.json").read_text()).items()]
    elif (run_dir / "metrics.json").is_file():
        summary = json.loads((run_dir / "metrics.json").read_text())["summary"]
        stages = [(run_dir.name, run_dir, summary)]
    else:
        raise FileNotFoundError(f"{run_dir} holds neither stages.json (a curriculum run) nor "
                                "metrics.json (one stage): pass a finished run's out_dir")
    rows = []  # in the order the stages finished
    for name, stage_dir, summary in sorted(stages, key=lambda s: _finished(s[1])):
        wall = float(summary["wall_s"])
        phases = summary.get("phases_s")
        if phases is None:
            phases = {p: _logged_seconds(stage_dir, f"{p}_s") for p in ("collect", "update")}
            phases = {p: s for p, s in phases.items() if s is not None}
            phases[UNSPLIT] = max(wall - sum(phases.values()), 0.0)
        rows.append({"stage": name, "wall_s": wall, "phases": phases})
    return rows
