"""A live flight: one fleet flown at the control rate in its own thread, steered by messages.

:class:`LiveSession` flies a policy in a one-fleet env, step after step, at ``dt`` divided
by the rate multiplier (0.1 s at ×1), on a fixed schedule: a step that ends after the next
one is due is followed at once by the next ones until the flight is back on schedule (a
slow reasoning step is made up by the cheap steps after it), as long as the flight is at
most :data:`CATCH_UP_S` behind. Further behind, the schedule starts again from now: the
fleet then flies as fast as the machine allows and the frames say so (an achieved control
rate below the target, a real-time factor below the multiplier). Messages (:meth:`LiveSession.handle`, plain dicts as the page sends them)
command the fleet or a group of its robots, pause, reset, change the rate and the MAST
message faults; every step publishes a frame (:func:`build_frame`) as JSON.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections import deque

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from compass_rl import keys
from compass_rl.config import Command
from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line
from compass_rl.evaluation.faults import FaultConfig, FaultyChannel
from compass_rl.evaluation.flight import read_command
from compass_rl.language.headings import velocity_to_heading
from compass_rl.live.messages import validate
from compass_rl.evaluation.metrics import fragments, heading_error_deg
from compass_rl.modules.gate import NOT_UNDERSTOOD
from compass_rl.precision import reuse_weight_casts
from compass_rl.modules.mast import MASTPolicy

#: The range of the rate multiplier (simulated seconds per wall second asked for).
RATES = (1 / 16, 16.0)
#: How far behind its schedule the flight may fall and still catch up [wall s]: one
#: reasoning period at 1 Hz, so a slow reasoning step is made up by the steps after it.
CATCH_UP_S = 1.0
#: Wall seconds over which the achieved control rate and real-time factor are measured.
RATE_WINDOW_S = 2.0


def build_frame(pos: np.ndarray, vel: np.ndarray, *, robot_command: np.ndarray,
                commands: list[Command], r_c: float, confidence: np.ndarray | None = None,
                held: np.ndarray | None = None) -> dict:
    """The fleet's state and readouts as the page draws them.

    Args:
        pos, vel: ``[N, 2]`` positions [m] and velocities [m/s] (x east, y north).
        robot_command: ``[N]`` which of ``commands`` each robot flies.
        commands: the commands in flight.
        r_c: communication radius [m] (the fragments are the components of its graph).
        confidence, held: ``[N]`` each robot's confidence in its reading and whether it
            holds position (:mod:`compass_rl.modules.gate`), where the policy reads them.

    Returns:
        ``pos`` and ``speed`` per robot (rounded to cm and cm/s); the centre of mass
        ``com``, its velocity ``com_vel`` and heading ``com_heading`` [deg]; the
        ``heading_error`` [deg] of the COM velocity against the commanded heading when every
        robot is commanded to move on one heading (else ``None``); ``fragments``;
        ``mean_speed``; and per command in flight (``groups``) its robots, its decoded
        heading, the error of its robots' mean velocity, their mean ``confidence`` and
        whether they are ``held`` (``None`` where the policy reads no confidence); the
        fleet's mean ``confidence``.
    """
    speed = np.linalg.norm(vel, axis=-1)
    com_vel = vel.mean(0)
    moving = speed.size and np.linalg.norm(com_vel) > 1e-9
    com_heading = float(velocity_to_heading(torch.as_tensor(com_vel))) if moving else None
    groups, targets = [], set()
    for c, command in enumerate(commands):
        members = robot_command == c
        if not members.any():
            continue
        group_vel = vel[members].mean(0)
        error = None
        if command.speed > 0 and np.linalg.norm(group_vel) > 1e-9:
            h = float(velocity_to_heading(torch.as_tensor(group_vel)))
            error = round(float(heading_error_deg(h, command.heading)), 2)
        targets.add(command.heading if command.speed > 0 else None)
        groups.append({"command": command.text, "robots": int(members.sum()),
                       "heading": command.heading, "speed": command.speed, "error": error,
                       "confidence": _mean(confidence, members),
                       "held": None if held is None else bool(held[members].all())})
    one = next(iter(targets)) if len(targets) == 1 else None
    error = (round(float(heading_error_deg(com_heading, one)), 2)
             if one is not None and com_heading is not None else None)
    return {
        "n": int(pos.shape[0]),
        "pos": np.round(pos, 2).tolist(),
        "speed": np.round(speed, 2).tolist(),
        "com": np.round(pos.mean(0), 3).tolist(),
        "com_vel": np.round(com_vel, 3).tolist(),
        "com_heading": None if com_heading is None else round(com_heading, 2),
        "heading_error": error,
        "fragments": fragments(pos, r_c),
        "mean_speed": round(float(speed.mean()), 3),
        "groups": groups,
        "confidence": _mean(confidence, slice(None)),
    }


def _mean(values: np.ndarray | None, members) -> float | None:
    return None if values is None else round(float(values[members].mean()), 3)


def fault_support(policy, n_agents: int) -> str | None:
    """Why the MAST message faults cannot act on ``policy`` at ``n_agents`` robots (None:
    they can)."""
    backbone = getattr(policy, "backbone", None)
    if backbone is None:
        return ("message faults act on the messages of a MAST backbone; this policy sends "
                "none (fly a trained MAST checkpoint)")
    if not isinstance(backbone, MASTPolicy):
        return (f"message faults are modelled for MAST, and this policy's backbone is "
                f"{type(backbone).__name__}")
    if backbone.neighbor_path(n_agents) != "dense":
        return (f"message faults run the dense neighbour path, and this backbone takes the "
                f"{backbone.neighbor_path(n_agents)!r} path at N = {n_agents}: fly fewer than "
                f"policy.sparse_from = {backbone.config.sparse_from} robots")
    return None


class LiveSession:
    """One fleet (``env.batch_size == 1``) flown live by ``policy``.

    Args:
        env: the env, already holding the first command's schedule.
        policy: the flight policy (expert or trained).
        command: the command the env's schedule holds.
        programs: a :class:`~compass_rl.live.programs.ProgramBank` for a policy that reads
            programs (new commands are encoded off the simulation thread), else None.
        label: how the page names the policy.
        seed: seeds the message losses.
    """

    def __init__(self, *, env, policy, command: Command, programs=None, label: str = "",
                 seed: int = 0):
        if env.batch_size != torch.Size([1]):
            raise ValueError("a live flight flies one fleet: build the env with batch_size=1")
        self.env, self.policy, self.programs = env, policy, programs
        self.label, self.seed = label, seed
        self.n, self.dt, self.r_c = env.n_agents, env.config.dt, env.config.r_c
        self.commands = [command]
        self.robot_command = np.zeros(self.n, dtype=np.int64)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        # new commands' programs are encoded here, one after the other, off the flight
        self._jobs: queue.Queue = queue.Queue()
        self._encoder = threading.Thread(target=self._encode_loop, name="live-encode",
                                         daemon=True)
        self._encoder.start()
        self._thread: threading.Thread | None = None
        self.paused, self.rate, self.episode = False, 1.0, 0
        self.fault_reason = fault_support(policy, self.n)
        self.faults = {"loss": 0.0, "delay": 0}
        self.status = {"id": 0, "level": "info", "text": f"flying {command.text!r}"}
        self.frame, self.frame_seq = "", 0
        self.steps = 0
        self._issued = 0  # commands accepted so far, and the last one of each robot
        self._robot_issued = np.zeros(self.n, dtype=np.int64)
        self._latency: deque = deque(maxlen=20)
        self._latency_all: deque = deque(maxlen=100_000)
        self.wall_s = 0.0  # wall seconds flown (pauses excluded)
        self._clock: deque = deque()  # (wall s, simulated s) of recent steps
        self._prompts = np.full(self.n, self._prompt_index(command), dtype=np.int64)
        self._td = None
        self._held: set[str] = set()  # the commands whose robots the gate holds
        self._apply()
        self.reset()

    # ------------------------------------------------------------------ the flight
    def start(self) -> "LiveSession":
        """Start the simulation thread (after compiling the policy's latent step, which
        would otherwise stall the first reasoning step by seconds)."""
        reasoner = getattr(self.policy, "reasoner", None)
        if reasoner is not None:
            reasoner.warm_up(self.n)
        self._thread = threading.Thread(target=self._run, name="live-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the simulation thread and the encoder (an encoding in flight is left to the
        daemon thread: it does not hold the process up)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self._jobs.put(None)

    def reset(self) -> None:
        """A fresh start of the fleet (the next seeded initial state); commands are kept."""
        with self._lock:
            self._td = self.env.reset()
            channel = getattr(getattr(self.policy, "backbone", None), "channel", None)
            if channel is not None:
                channel.reset()
            self.episode += 1
            self._clock.clear()
            self._publish()

    def step(self) -> None:
        """One control step (the policy, then the env), timed."""
        with self._lock, torch.no_grad():
            start = time.perf_counter()
            td = self.policy(self._td)
            self._latency.append(time.perf_counter() - start)
            self._latency_all.append(self._latency[-1])
            td = self.env.step(td)
            self._td = step_mdp(td, keep_other=True, reward_keys=self.env.reward_keys,
                                done_keys=self.env.done_keys, action_keys=self.env.action_keys)
            self.steps += 1
            self._clock.append((time.perf_counter(), float(self._td[keys.TIME].reshape(-1)[0])))
            while self._clock and self._clock[-1][0] - self._clock[0][0] > RATE_WINDOW_S:
                self._clock.popleft()
            self._publish()

    def _run(self) -> None:
        with reuse_weight_casts():  # the policy's weights stay fixed for the whole session
            self._fly()

    def _fly(self) -> None:
        due = last = time.perf_counter()
        while not self._stop.is_set():
            if self.paused:
                self._clock.clear()
                self._stop.wait(0.05)
                due = last = time.perf_counter()
                continue
            try:
                self.step()
            except Exception as err:  # noqa: BLE001 - the page says why; reset flies again
                self.paused = True
                self.set_status("error", f"the flight stopped: {one_line(err)} (reset, or "
                                         "send a command and resume)")
                with self._lock:
                    self._publish()
                continue
            due += self.dt / self.rate
            now = time.perf_counter()
            if due < now - CATCH_UP_S:  # too far behind to catch up: on schedule from now
                due = now
            elif due > now:
                self._stop.wait(due - now)
            now = time.perf_counter()
            self.wall_s, last = self.wall_s + now - last, now

    def summary(self) -> dict:
        """The whole flight's rates: control steps, wall seconds flown (pauses excluded),
        the mean control rate [Hz] and real-time factor, and the policy's step latency [ms]
        (mean, 95th percentile, max)."""
        lat = np.array(self._latency_all) * 1e3
        wall = self.wall_s
        return {"policy": self.label, "n_agents": self.n, "steps": self.steps,
                "wall_s": round(wall, 2), "rate": self.rate,
                "control_hz": round(self.steps / wall, 2) if wall else None,
                "real_time_factor": round(self.steps * self.dt / wall, 3) if wall else None,
                "step_ms": round(float(lat.mean()), 2) if lat.size else None,
                "step_ms_p95": round(float(np.percentile(lat, 95)), 2) if lat.size else None,
                "step_ms_max": round(float(lat.max()), 2) if lat.size else None}

    def rates(self) -> dict:
        """The achieved control rate [Hz] and real-time factor over the last
        :data:`RATE_WINDOW_S` seconds, beside their targets, and the policy's step latency."""
        clock = list(self._clock)
        hz = rtf = None
        if len(clock) >= 2 and clock[-1][0] > clock[0][0]:
            wall = clock[-1][0] - clock[0][0]
            hz, rtf = (len(clock) - 1) / wall, (clock[-1][1] - clock[0][1]) / wall
        lat = list(self._latency)
        return {"control_hz": None if hz is None else round(hz, 2),
                "target_hz": round(self.rate / self.dt, 3),
                "real_time_factor": None if rtf is None else round(rtf, 3),
                "rate": self.rate,
                "step_ms": round(1e3 * float(np.mean(lat)), 2) if lat else None,
                "step_ms_max": round(1e3 * max(lat), 2) if lat else None}

    def _publish(self) -> None:
        agents = self._td[keys.AGENTS]
        reading = {name: (agents[key[-1]][0, :, 0].float().cpu().numpy()
                          if key[-1] in agents.keys() else None)
                   for name, key in (("confidence", keys.CONFIDENCE), ("held", keys.HELD))}
        frame = build_frame(agents["position"][0].cpu().numpy(),
                            agents["velocity"][0].cpu().numpy(),
                            robot_command=self.robot_command, commands=self.commands,
                            r_c=self.r_c, **reading)
        self._say_held(frame["groups"])
        frame.update(type="frame", seq=self.frame_seq + 1, episode=self.episode,
                     t=round(float(self._td[keys.TIME].reshape(-1)[0]), 2), paused=self.paused,
                     policy=self.label, r_c=self.r_c, dt=self.dt, status=dict(self.status),
                     faults={**self.faults, "available": self.fault_reason is None,
                             "reason": self.fault_reason}, **self.rates())
        self.frame, self.frame_seq = json.dumps(frame, separators=(",", ":")), frame["seq"]

    def _say_held(self, groups: list[dict]) -> None:
        """Tell the page once when a command's robots start to hold (the gate)."""
        held = {g["command"]: g["confidence"] for g in groups if g["held"]}
        for text in held.keys() - self._held:
            self.status = {"id": self.status["id"] + 1, "level": "error",
                           "text": f"{text!r}: {NOT_UNDERSTOOD} (confidence {held[text]:.2f} "
                                   f"< min_confidence {self.policy.min_confidence:g}); its "
                                   "robots hold position"}
        self._held = set(held)

    # ------------------------------------------------------------------ messages
    def set_status(self, level: str, text: str) -> dict:
        with self._lock:
            self.status = {"id": self.status["id"] + 1, "level": level, "text": text}
            return {"type": level, "message": text}

    def handle(self, message: dict) -> dict:
        """Act on one message from the page, once it passes its schema
        (:func:`~compass_rl.live.messages.validate`); the reply is ``{"type": "info" |
        "busy" | "error", "message": ...}`` (a refused command is the same one line
        ``fly.py`` prints)."""
        handlers = {"command": self._command, "pause": self._pause, "reset": self._reset,
                    "rate": self._rate, "faults": self._faults}
        try:
            return handlers[validate(message, self.n)["type"]](message)
        except (ValueError, TypeError) as err:
            return self.set_status("error", one_line(err))
        except SystemExit as err:
            return self.set_status("error", one_line(Exception(err.code)))

    def _command(self, message: dict) -> dict:
        text = read_command(" ".join(message.get("text", "").split()), None)
        command = make_schedule(command=text, heading=message.get("heading")).commands[0]
        robots = self._robots(message.get("robots"))
        who = "the fleet" if len(robots) == self.n else f"{len(robots)} robots"
        with self._lock:
            self._issued += 1  # robots commanded again drop out of a command still encoding
            self._robot_issued[robots] = issued = self._issued
            ready = self.programs is None or self.programs.has(self.programs.index_of(command))
            if ready:
                self._assign(command, robots)
        if ready:
            return self.set_status("info", f"{who}: flying {command.text!r}")
        self._jobs.put((command, robots, issued))
        return self.set_status("busy", f"encoding {command.text!r}… (the fleet flies on)")

    def _encode_loop(self) -> None:
        while (job := self._jobs.get()) is not None:
            self._encode_then_fly(*job)

    def _encode_then_fly(self, command: Command, robots: np.ndarray, issued: int) -> None:
        try:
            prepared = self.programs.prepare(command)
            with self._lock:
                self.programs.install(prepared)
                robots = robots[self._robot_issued[robots] == issued]
                if robots.size == 0:  # every robot was commanded again meanwhile
                    self.set_status("info", f"encoded {command.text!r}; later commands fly")
                    return
                self._assign(command, robots)
            who = "the fleet" if len(robots) == self.n else f"{len(robots)} robots"
            self.set_status("info", f"{who}: flying {command.text!r}")
        except Exception as err:  # noqa: BLE001 - shown in the page, the flight goes on
            self.set_status("error", one_line(err))

    def _robots(self, robots) -> np.ndarray:
        if robots is None:
            return np.arange(self.n)
        picked = np.unique(np.asarray(robots, dtype=np.int64).reshape(-1))  # in [0, n)
        if picked.size == 0:
            raise ValueError("no robots selected: drag a box round some robots, or clear the "
                             "selection to command the fleet")
        return picked

    def _prompt_index(self, command: Command) -> int:
        if self.programs is not None:
            return self.programs.index_of(command)
        index = command.prompt_index
        return index if isinstance(index, int) else -1

    def _assign(self, command: Command, robots: np.ndarray) -> None:
        """``command`` for ``robots`` (under the lock), and the env's tables to match."""
        ids = [c for c in range(len(self.commands)) if self.commands[c] == command]
        if ids:
            c = ids[0]
        else:
            self.commands.append(command)
            c = len(self.commands) - 1
        self.robot_command[robots] = c
        self._prompts[robots] = self._prompt_index(command)
        used = sorted(set(self.robot_command.tolist()))  # drop the commands nobody flies
        self.commands = [self.commands[u] for u in used]
        self.robot_command = np.searchsorted(used, self.robot_command)
        self._apply()
        self._publish()

    def _apply(self) -> None:
        heading = [self.commands[c].heading_or_zero for c in self.robot_command]
        speed = [float(self.commands[c].speed) for c in self.robot_command]
        self.env.set_robot_commands(heading, speed, self._prompts.copy())

    def _pause(self, message: dict) -> dict:
        self.paused = bool(message.get("paused", not self.paused))
        with self._lock:
            self._publish()
        return self.set_status("info", "paused" if self.paused else "flying")

    def _reset(self, message: dict) -> dict:
        self.reset()
        return self.set_status("info", "reset: a fresh start, the same commands")

    def set_rate(self, value) -> float:
        """Set the target rate multiplier (clamped to :data:`RATES`); the rate set.

        Raises:
            ValueError: not a number > 0.
        """
        if (not isinstance(value, (int, float)) or isinstance(value, bool)
                or not math.isfinite(value) or value <= 0):
            raise ValueError(f"rate={value!r} is invalid: give a multiplier > 0")
        self.rate = float(min(max(value, RATES[0]), RATES[1]))
        return self.rate

    def _rate(self, message: dict) -> dict:
        self.set_rate(message.get("value"))
        return self.set_status("info", f"target rate ×{self.rate:g} "
                                       f"({self.rate / self.dt:g} steps per second)")

    def _faults(self, message: dict) -> dict:
        if self.fault_reason is not None:
            raise ValueError(self.fault_reason)
        loss, delay = message.get("loss", 0.0), message.get("delay", 0)
        config = FaultConfig(delay_steps=delay, loss=float(loss), seed=self.seed)
        with self._lock:
            self.policy.backbone.channel = (FaultyChannel(config) if delay or loss else None)
            self.faults = {"loss": float(loss), "delay": delay}
            self._publish()
        return self.set_status("info", f"messages: loss p = {float(loss):g}, delay k = {delay} "
                                       "steps" if delay or loss else "messages: a perfect channel")
