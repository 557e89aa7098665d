"""The centralised LLM controller baseline (paper: "Results", the centralised-LLM figure).

One LLM receives the operator's command and every robot's state as text and must reply
with an acceleration for every robot, as JSON. It speaks the OpenAI-compatible
chat-completions protocol, so the same code flies a hosted frontier model (``base_url``
and ``model`` from config, the API key only from an environment variable) or a local
server such as ``transformers serve``.

Replies are parsed strictly (:func:`parse_accelerations`): unparsable JSON, a wrong number
of actions or a non-numeric value is answered with the error and retried up to
``max_retries`` times; after that the fleet keeps its previous actions. Every query is
recorded (latency, attempts, the kind of each failure, tokens) in
:attr:`CentralizedLLMController.records`.

Timing: the LLM is queried every ``control_every`` control steps and its actions are held
in between. The simulation waits for each reply, so latency is measured and reported but
does not delay the simulated robots.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import re
import time
from dataclasses import dataclass
from typing import Protocol
from urllib.parse import urlparse

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from compass_rl import keys
from compass_rl.config import CommandSchedule
from compass_rl.evaluation.plots import plt

#: The paper's three prompt variants.
PROMPTS = ("baseline", "no_uniform", "image")
#: Kinds of malformed reply, in the order they are checked.
FAILURE_KINDS = ("json", "schema", "count", "value")
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1", "0.0.0.0")
#: What the name of an environment variable looks like.
ENV_VAR_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
#: Prefixes of common API keys.
KEY_PREFIXES = ("sk-", "sk_live_", "sk_test_")


def looks_like_a_key(value: str) -> bool:
    """Whether ``value`` looks like an API key rather than an environment variable's name:
    not a valid name, a key prefix, or 20+ characters mixing lower case, upper case and
    digits (names are conventionally upper case: ``OPENAI_API_KEY``)."""
    if not ENV_VAR_NAME.match(value) or value.startswith(KEY_PREFIXES):
        return True
    mixed = (any(c.islower() for c in value) and any(c.isupper() for c in value)
             and any(c.isdigit() for c in value))
    return len(value) >= 20 and mixed


class ReplyError(ValueError):
    """A reply that does not hold exactly one finite acceleration per robot.

    Attributes:
        kind: one of :data:`FAILURE_KINDS`.
    """

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class LLMUnavailable(RuntimeError):
    """The server could not be reached or did not answer within the timeout."""


@dataclass(frozen=True, kw_only=True)
class LLMControllerConfig:
    """Settings of the centralised LLM controller.

    Attributes:
        base_url: OpenAI-compatible endpoint, e.g. ``http://127.0.0.1:8000/v1``.
        model: model id the server knows (for ``transformers serve``: the folder path).
        api_key_env: name of the environment variable holding the API key; required for
            a hosted (non-local) endpoint, ``None`` for a local server. The key itself is
            never part of the config, so it is never logged: a value that looks like a key
            is refused without being shown, and so is a key sent over plain ``http://`` to
            a host other than this machine.
        prompt: ``baseline`` (flock with uniform spacing), ``no_uniform`` (flock, no
            spacing request) or ``image`` (baseline + a rendered picture of the fleet).
        control_every: control steps per LLM query; actions are held in between.
        max_retries: further attempts after a malformed reply (0: none).
        timeout_s: seconds to wait for one reply before the flight stops.
        temperature: sampling temperature.
        max_tokens: reply budget; ``None``: ``reply_tokens_per_robot * N + 64``.
        reply_tokens_per_robot: tokens one ``[ax, ay]`` pair takes, for budgets and checks.
        context_tokens: the model's context window (prompt + reply), checked before flying.
        tokenizer: a local tokenizer folder to count prompt tokens with; ``None``: estimate
            one token per 2 characters (numbers tokenize digit by digit).
        decimals: decimals of the states written into the prompt.
    """

    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = ""
    api_key_env: str | None = None
    prompt: str = "baseline"
    control_every: int = 10
    max_retries: int = 2
    timeout_s: float = 120.0
    temperature: float = 0.0
    max_tokens: int | None = None
    reply_tokens_per_robot: int = 16
    context_tokens: int = 8192
    tokenizer: str | None = None
    decimals: int = 1

    def __post_init__(self):
        if self.prompt not in PROMPTS:
            raise ValueError(f"llm.prompt={self.prompt!r} is unknown: choose one of {PROMPTS}")
        if not self.model:
            raise ValueError("llm.model is empty: give the model id the server serves (for "
                             "transformers serve, the folder it was started with)")
        for name in ("control_every", "reply_tokens_per_robot", "context_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"llm.{name}={getattr(self, name)} is invalid: it must be >= 1")
        if self.max_retries < 0 or self.decimals < 0:
            raise ValueError(f"llm.max_retries={self.max_retries} and llm.decimals="
                             f"{self.decimals} must be >= 0")
        if not self.timeout_s > 0:
            raise ValueError(f"llm.timeout_s={self.timeout_s} is invalid: it must be > 0 s")
        if self.max_tokens is not None and self.max_tokens < 1:
            raise ValueError(f"llm.max_tokens={self.max_tokens} is invalid: use >= 1 or null")
        if self.api_key_env and looks_like_a_key(self.api_key_env):
            raise ValueError("llm.api_key_env looks like an API key, not the name of an "
                             "environment variable (the value is not shown): export the key "
                             "(export OPENAI_API_KEY=<key>) and pass its name "
                             "(llm.api_key_env=OPENAI_API_KEY)")
        if self.api_key_env and urlparse(self.base_url).scheme == "http" and not self.is_local:
            raise ValueError(f"llm.base_url={self.base_url!r} is plain http to another host: "
                             "the key in llm.api_key_env would travel unencrypted; use https:// "
                             "(or a server on this machine, 127.0.0.1)")

    @property
    def is_local(self) -> bool:
        return urlparse(self.base_url).hostname in LOCAL_HOSTS

    def api_key(self) -> str:
        """The key from ``api_key_env`` (a placeholder for a local server without one).

        Raises:
            ValueError: a hosted endpoint without a key, or a named variable that is unset.
        """
        if self.api_key_env:
            key = os.environ.get(self.api_key_env)
            if not key:
                raise ValueError(f"llm.api_key_env={self.api_key_env!r} is not set in the "
                                 f"environment: export {self.api_key_env}=<key> first")
            return key
        if not self.is_local:
            raise ValueError(f"llm.base_url={self.base_url!r} is a hosted endpoint but no key "
                             "is configured: set llm.api_key_env to the name of the "
                             "environment variable that holds it")
        return "not-needed"

    def reply_budget(self, n_agents: int) -> int:
        return self.max_tokens or self.reply_tokens_per_robot * n_agents + 64


# ----------------------------------------------------------------------------- parsing
_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.DOTALL)


def _json_span(text: str) -> str:
    """The JSON part of a reply: a fenced block, else the outermost {...} or [...]."""
    fenced = _FENCE.search(text)
    if fenced:
        return fenced.group(1).strip()
    starts = [i for i in (text.find("{"), text.find("[")) if i >= 0]
    if not starts:
        return text.strip()
    start = min(starts)
    end = text.rfind("}" if text[start] == "{" else "]")
    return text[start:end + 1] if end > start else text[start:]


def parse_accelerations(text: str, n_agents: int) -> np.ndarray:
    """Strictly parse ``{"accelerations": [[ax, ay], ...]}`` (or the bare list).

    Args:
        text: the model's reply (a fenced ```json block or surrounding prose is allowed).
        n_agents: how many pairs the reply must hold.

    Returns:
        ``[n_agents, 2]`` float array.

    Raises:
        ReplyError: ``json`` (not parsable), ``schema`` (not a list of pairs), ``count``
            (wrong number of pairs) or ``value`` (a non-numeric or non-finite entry).
    """
    try:
        data = json.loads(_json_span(text or ""))
    except json.JSONDecodeError as err:
        raise ReplyError("json", f"the reply is not valid JSON ({err.msg} at char {err.pos})")
    if isinstance(data, dict):
        if "accelerations" not in data:
            raise ReplyError("schema", 'the JSON object has no "accelerations" key')
        data = data["accelerations"]
    if not isinstance(data, list) or not all(isinstance(a, (list, tuple)) for a in data):
        raise ReplyError("schema", '"accelerations" must be a list of [ax, ay] pairs')
    if len(data) != n_agents:
        raise ReplyError("count", f"the reply has {len(data)} accelerations; exactly {n_agents} "
                                  "are needed, one per robot in order")
    out = np.empty((n_agents, 2))
    for i, pair in enumerate(data):
        if len(pair) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                     for v in pair):
            raise ReplyError("value", f"acceleration {i} is {pair!r}: it must be two numbers "
                                      "[ax, ay]")
        if not all(math.isfinite(v) for v in pair):
            raise ReplyError("value", f"acceleration {i} is {pair!r}: it must be finite")
        out[i] = pair
    return out


# ----------------------------------------------------------------------------- prompts
def _task(prompt: str, *, n: int, a_max: float, period: float) -> str:
    spacing = (" and keep a uniform distance between neighbouring robots" if prompt != "no_uniform"
               else "")
    picture = " A picture of the fleet is attached." if prompt == "image" else ""
    return (f"You are the centralised flight controller of a fleet of {n} robots in the plane "
            "(x east, y north, metres; velocities in m/s). Each robot is a double integrator: "
            f"you set its acceleration [ax, ay] in m/s^2 (norm at most {a_max:g}), held for "
            f"{period:g} s until your next reply. Follow the operator's command: fly the whole "
            "fleet as one flock at 5 m/s in the commanded direction (for stop: bring every "
            f"robot to rest){spacing}.{picture} Reply with JSON only, exactly "
            '{"accelerations": [[ax, ay], ...]} with one pair per robot, in robot order.')


def state_text(pos: np.ndarray, vel: np.ndarray, *, decimals: int) -> str:
    """One line per robot: ``robot i: pos (x, y), vel (vx, vy)``."""
    f = f"{{:.{decimals}f}}"
    return "\n".join(f"robot {i}: pos ({f.format(p[0])}, {f.format(p[1])}), "
                     f"vel ({f.format(v[0])}, {f.format(v[1])})"
                     for i, (p, v) in enumerate(zip(pos, vel)))


def fleet_png(pos: np.ndarray, vel: np.ndarray) -> bytes:
    """A top-down picture of the fleet (robots and velocity arrows) as PNG bytes."""
    fig, ax = plt.subplots(figsize=(4, 4), dpi=80)
    ax.quiver(pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1], angles="xy", width=0.004)
    ax.scatter(pos[:, 0], pos[:, 1], s=6, c="k")
    ax.set_aspect("equal")
    ax.set_xlabel("x, east [m]")
    ax.set_ylabel("y, north [m]")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _user_text(config: LLMControllerConfig, *, command: str, pos: np.ndarray, vel: np.ndarray,
               t: float) -> str:
    return (f'Operator command: "{command}"\nState at t = {t:.1f} s:\n'
            f"{state_text(pos, vel, decimals=config.decimals)}")


def build_messages(config: LLMControllerConfig, *, command: str, pos: np.ndarray,
                   vel: np.ndarray, t: float, a_max: float, period: float) -> list[dict]:
    """The chat messages of one query: the task (system) and the fleet's state (user)."""
    user = _user_text(config, command=command, pos=pos, vel=vel, t=t)
    content: str | list[dict] = user
    if config.prompt == "image":
        url = "data:image/png;base64," + base64.b64encode(fleet_png(pos, vel)).decode()
        content = [{"type": "text", "text": user}, {"type": "image_url", "image_url": {"url": url}}]
    return [{"role": "system", "content": _task(config.prompt, n=len(pos), a_max=a_max,
                                                period=period)},
            {"role": "user", "content": content}]


# ----------------------------------------------------------------------------- clients
class ChatClient(Protocol):
    def complete(self, messages: list[dict], *, max_tokens: int) -> tuple[str, int, int]:
        """``(reply text, prompt tokens, completion tokens)``."""


class OpenAIChatClient:
    """Chat completions over the OpenAI-compatible protocol (the ``openai`` package).

    Raises on use:
        LLMUnavailable: the server is unreachable or exceeds ``timeout_s``.
    """

    def __init__(self, config: LLMControllerConfig):
        try:
            from openai import OpenAI
        except ImportError as err:
            raise ImportError("the centralised LLM controller needs the openai client: "
                              "pip install 'transformers[serving]' (or openai)") from err
        self.config = config
        self.client = OpenAI(base_url=config.base_url, api_key=config.api_key(),
                             timeout=config.timeout_s, max_retries=0)

    def complete(self, messages: list[dict], *, max_tokens: int) -> tuple[str, int, int]:
        import openai

        try:
            reply = self.client.chat.completions.create(
                model=self.config.model, messages=messages, max_tokens=max_tokens,
                temperature=self.config.temperature)
        except openai.APITimeoutError as err:
            raise LLMUnavailable(f"the LLM at {self.config.base_url} did not answer within "
                                 f"llm.timeout_s={self.config.timeout_s:g} s") from err
        except openai.APIConnectionError as err:
            raise LLMUnavailable(f"the LLM server at {self.config.base_url} cannot be reached: "
                                 "start it (e.g. transformers serve <model> --port P) or fix "
                                 "llm.base_url") from err
        except openai.APIStatusError as err:
            raise LLMUnavailable(f"the LLM server at {self.config.base_url} answered HTTP "
                                 f"{err.status_code}: {err.message}") from err
        usage = reply.usage
        return (reply.choices[0].message.content or "", getattr(usage, "prompt_tokens", 0) or 0,
                getattr(usage, "completion_tokens", 0) or 0)


# ----------------------------------------------------------------------------- controller
def prompt_tokens(config: LLMControllerConfig, n_agents: int, *, a_max: float, period: float,
                  tokenizer=None) -> int:
    """Text tokens of a query for ``n_agents`` robots with worst-case-width numbers (an
    attached image is not counted)."""
    pos = np.full((n_agents, 2), -888.8)
    text = (_task(config.prompt, n=n_agents, a_max=a_max, period=period)
            + _user_text(config, command="fly toward twelve o'clock", pos=pos, vel=pos, t=888.8))
    return len(tokenizer(text)["input_ids"]) if tokenizer is not None else math.ceil(len(text) / 2)


def check_context(config: LLMControllerConfig, n_agents: int, *, a_max: float, period: float,
                  tokenizer=None) -> None:
    """Raise before flying if the prompt and reply for ``n_agents`` overflow the context.

    Raises:
        ValueError: naming the N from which the controller overflows.
    """
    def need(n):
        return prompt_tokens(config, n, a_max=a_max, period=period,
                             tokenizer=tokenizer) + config.reply_budget(n)

    if need(n_agents) <= config.context_tokens:
        return
    lo, hi = 1, n_agents  # need() grows with N: bisect the first N that overflows
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if need(mid) <= config.context_tokens else (lo, mid)
    raise ValueError(f"the centralised LLM query for N={n_agents} needs ~{need(n_agents)} tokens "
                     f"(prompt + reply) but llm.context_tokens={config.context_tokens}: it "
                     f"overflows from N={lo}; fly at most N={lo - 1} robots or use a model "
                     "with a longer context")


class CentralizedLLMController(TensorDictModuleBase):
    """Every robot's acceleration from one LLM reply, queried every ``control_every`` steps.

    Reads positions, velocities and the time; writes ``("agents", "action")``.

    Args:
        config: the controller's settings.
        client: a :class:`ChatClient` (default: :class:`OpenAIChatClient` of ``config``).
        schedule: the command schedule flown (the command text is read at each query).
        n_agents: robots per fleet (the context is checked for it up front).
        a_max: the env's acceleration limit (replies are norm-clipped by the env).
        dt: the control period (s).
        tokenizer: counts prompt tokens for the context check (``None``: estimate).
    """

    label = "centralized_llm"

    def __init__(self, *, config: LLMControllerConfig, schedule: CommandSchedule, n_agents: int,
                 a_max: float, dt: float, client: ChatClient | None = None, tokenizer=None):
        super().__init__()
        self.config, self.schedule, self.a_max, self.dt = config, schedule, a_max, float(dt)
        check_context(config, n_agents, a_max=a_max, period=self.period, tokenizer=tokenizer)
        self.client = client if client is not None else OpenAIChatClient(config)
        self.in_keys = [keys.POSITION, keys.VELOCITY, keys.TIME]
        self.out_keys = [keys.ACTION]
        self.held: torch.Tensor | None = None
        self.records: list[dict] = []

    @property
    def period(self) -> float:
        return self.config.control_every * self.dt

    def query(self, pos: np.ndarray, vel: np.ndarray, *, t: float, fleet: int) -> np.ndarray | None:
        """One query with retries; returns ``[N, 2]`` or ``None`` when every attempt failed."""
        c = self.config
        messages = build_messages(c, command=self.schedule.at(t).text, pos=pos, vel=vel, t=t,
                                  a_max=self.a_max, period=self.period)
        record = {"time": t, "fleet": fleet, "n_agents": len(pos), "attempts": 0,
                  "latency_s": 0.0, "prompt_tokens": 0, "completion_tokens": 0, "ok": False,
                  **{f"failures_{k}": 0 for k in FAILURE_KINDS}}
        actions = None
        for _ in range(1 + c.max_retries):
            t0 = time.perf_counter()
            text, p_tok, c_tok = self.client.complete(messages, max_tokens=c.reply_budget(len(pos)))
            record["latency_s"] += time.perf_counter() - t0
            record["attempts"] += 1
            record["prompt_tokens"] += p_tok
            record["completion_tokens"] += c_tok
            try:
                actions = parse_accelerations(text, len(pos))
                record["ok"] = True
                break
            except ReplyError as err:
                record[f"failures_{err.kind}"] += 1
                # hand-engineered feedback: the model sees its reply and what was wrong
                messages = [*messages, {"role": "assistant", "content": text},
                            {"role": "user", "content": f"{err} Reply again with JSON only."}]
        record["retries"] = record["attempts"] - 1
        self.records.append(record)
        return actions

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pos, vel = td.get(keys.POSITION), td.get(keys.VELOCITY)
        step = torch.round(td.get(keys.TIME).reshape(-1) / self.dt).long()
        held = (torch.zeros_like(pos) if self.held is None or self.held.shape != pos.shape
                else self.held.clone())
        for b in range(pos.shape[0]):
            if int(step[b]) % self.config.control_every:
                continue
            out = self.query(pos[b].cpu().numpy(), vel[b].cpu().numpy(),
                             t=float(step[b]) * self.dt, fleet=b)
            if out is not None:  # else the previous actions stay in force
                held[b] = torch.as_tensor(out, dtype=pos.dtype, device=pos.device)
        self.held = held
        td.set(keys.ACTION, held.clone())  # the env must not alias the held actions
        return td

    def report(self) -> dict:
        """Totals over the flight's queries (means per query where it says so)."""
        r = self.records
        if not r:
            return {"queries": 0}
        out = {"queries": len(r), "failed_queries": sum(not x["ok"] for x in r),
               "retries": sum(x["retries"] for x in r),
               "mean_latency_s": float(np.mean([x["latency_s"] for x in r])),
               "mean_prompt_tokens": float(np.mean([x["prompt_tokens"] for x in r])),
               "mean_completion_tokens": float(np.mean([x["completion_tokens"] for x in r]))}
        out |= {f"failures_{k}": sum(x[f"failures_{k}"] for x in r) for k in FAILURE_KINDS}
        return out
