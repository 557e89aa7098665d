"""The centralised LLM controller: the strict parser, prompts, bad input, and a real flight
against a local ``transformers serve`` of the embedded SmolLM2."""

import base64
import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from compass_rl import keys
from compass_rl.envs.builders import make_schedule
from compass_rl.evaluation.llm_controller import (CentralizedLLMController, LLMControllerConfig,
                                       LLMUnavailable, ReplyError, build_messages,
                                       check_context, parse_accelerations)

from conftest import build_env

ROOT = Path(__file__).resolve().parents[1]

GOOD = {
    '{"accelerations": [[1, 0], [0.5, -2.5]]}': [[1, 0], [0.5, -2.5]],
    "[[1, 0], [0.5, -2.5]]": [[1, 0], [0.5, -2.5]],
    'Sure:\n```json\n{"accelerations": [[1.0, 0.0], [0.5, -2.5]]}\n```\nDone.': [[1, 0], [0.5, -2.5]],
    'Here you go {"accelerations": [[1e-1, 2], [-0, 3]]} hope it helps': [[0.1, 2], [0, 3]],
}
BAD = [
    ("", "json"),
    ("I cannot do that.", "json"),
    ('{"accelerations": [[1, 0], [0.5, -2.5]', "json"),
    ('{"actions": [[1, 0], [0.5, -2.5]]}', "schema"),
    ('{"accelerations": "fast"}', "schema"),
    ('{"accelerations": [1, 0, 0.5, -2.5]}', "schema"),
    ('{"accelerations": [[1, 0]]}', "count"),
    ('{"accelerations": [[1, 0], [0, 0], [2, 2]]}', "count"),
    ('{"accelerations": [[1, "east"], [0, 0]]}', "value"),
    ('{"accelerations": [[1, 0, 3], [0, 0]]}', "value"),
    ('{"accelerations": [[true, 0], [0, 0]]}', "value"),
    ('{"accelerations": [[NaN, 0], [0, 0]]}', "value"),
]


@pytest.mark.parametrize("text", list(GOOD))
def test_parser_accepts_well_formed_replies(text):
    np.testing.assert_allclose(parse_accelerations(text, 2), GOOD[text])


@pytest.mark.parametrize("text,kind", BAD)
def test_parser_names_what_is_wrong(text, kind):
    with pytest.raises(ReplyError) as err:
        parse_accelerations(text, 2)
    assert err.value.kind == kind
    assert str(err.value)


def test_prompt_variants_hold_every_robot_and_the_image():
    pos = np.array([[0.0, 1.0], [2.5, -3.0], [4.0, 4.0]])
    vel = np.array([[5.0, 0.0], [0.0, 5.0], [-1.0, 1.0]])
    msgs = {p: build_messages(LLMControllerConfig(model="m", prompt=p), command="go east",
                              pos=pos, vel=vel, t=2.0, a_max=5.0, period=1.0)
            for p in ("baseline", "no_uniform", "image")}
    user = msgs["baseline"][1]["content"]
    assert 'Operator command: "go east"' in user
    assert "robot 1: pos (2.5, -3.0), vel (0.0, 5.0)" in user and "robot 3" not in user
    assert "uniform distance" in msgs["baseline"][0]["content"]
    assert "uniform distance" not in msgs["no_uniform"][0]["content"]
    text, image = msgs["image"][1]["content"]
    assert text["text"] == user
    png = base64.b64decode(image["image_url"]["url"].split(",", 1)[1])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_context_check_names_the_overflowing_n():
    config = LLMControllerConfig(model="m", context_tokens=4096)
    check_context(config, 8, a_max=5.0, period=1.0)
    with pytest.raises(ValueError, match=r"N=1024 .* overflows from N=(\d+)") as err:
        check_context(config, 1024, a_max=5.0, period=1.0)
    first = int(err.value.args[0].split("overflows from N=")[1].split(";")[0])
    check_context(config, first - 1, a_max=5.0, period=1.0)
    with pytest.raises(ValueError):
        check_context(config, first, a_max=5.0, period=1.0)


def test_bad_settings_and_missing_key(monkeypatch):
    with pytest.raises(ValueError, match="llm.prompt='poem' is unknown"):
        LLMControllerConfig(model="m", prompt="poem")
    with pytest.raises(ValueError, match="llm.model is empty"):
        LLMControllerConfig()
    hosted = LLMControllerConfig(model="m", base_url="https://api.example.com/v1")
    with pytest.raises(ValueError, match="hosted endpoint but no key"):
        hosted.api_key()
    monkeypatch.delenv("COMPASS_TEST_KEY", raising=False)
    named = LLMControllerConfig(model="m", base_url="https://api.example.com/v1",
                                api_key_env="COMPASS_TEST_KEY")
    with pytest.raises(ValueError, match="export COMPASS_TEST_KEY"):
        named.api_key()
    monkeypatch.setenv("COMPASS_TEST_KEY", "sk-secret")
    assert named.api_key() == "sk-secret"
    assert "sk-secret" not in repr(named)  # the key never lives in the config


@pytest.mark.parametrize("base_url", ["http://api.example.com/v1", "http://10.0.0.7:8000/v1"])
def test_key_over_plain_http_to_another_host_is_refused(base_url):
    with pytest.raises(ValueError, match="plain http to another host: the key in "
                                         "llm.api_key_env would travel unencrypted") as err:
        LLMControllerConfig(model="m", base_url=base_url, api_key_env="PROVIDER_API_KEY")
    assert "\n" not in str(err.value)
    LLMControllerConfig(model="m", base_url=base_url)  # no key, nothing to leak


@pytest.mark.parametrize("base_url", ["http://127.0.0.1:8000/v1", "http://localhost:8000/v1",
                                      "http://[::1]:8000/v1", "https://api.example.com/v1"])
def test_key_over_loopback_or_https_is_allowed(base_url):
    LLMControllerConfig(model="m", base_url=base_url, api_key_env="PROVIDER_API_KEY")


@pytest.mark.parametrize("value", ["sk-proj-4f9Qx7LmZ2", "sk_live_abc", "AbCdEf1234567890GhIjKl",
                                   "hf_XyZ12AbC34dEf56GhI78jK", "key with spaces", "9KEY"])
def test_api_key_env_holding_a_key_is_refused_without_showing_it(value):
    with pytest.raises(ValueError, match="llm.api_key_env looks like an API key") as err:
        LLMControllerConfig(model="m", base_url="https://api.example.com/v1", api_key_env=value)
    assert value not in str(err.value)


@pytest.mark.parametrize("name", ["OPENAI_API_KEY", "PROVIDER_API_KEY", "my_key", "HF_TOKEN"])
def test_api_key_env_variable_names_are_accepted(name):
    assert LLMControllerConfig(model="m", base_url="https://x.example/v1",
                               api_key_env=name).api_key_env == name


class ScriptedClient:
    """Replays fixed replies (the protocol is tested against a real server below)."""

    def __init__(self, replies):
        self.replies, self.calls = list(replies), []

    def complete(self, messages, *, max_tokens):
        self.calls.append(messages)
        return self.replies.pop(0), 100, 20


def test_retries_feed_the_error_back_and_actions_are_held():
    env = build_env(n_agents=2, batch_size=1)
    good = '{"accelerations": [[1, 0], [0, 1]]}'
    client = ScriptedClient(['{"accelerations": [[1, 0]]}', good, "no json", "no json", "no"])
    ctrl = CentralizedLLMController(config=LLMControllerConfig(model="m", control_every=3,
                                                               max_retries=2),
                                    schedule=make_schedule(command="go east"), n_agents=2,
                                    a_max=5.0, dt=0.1, client=client)
    rollout = env.rollout(5, ctrl, break_when_any_done=False)
    actions = rollout[keys.ACTION][0]
    # t=0: one count failure, then accepted; held for steps 1-2; t=0.3: 3 failures -> held
    assert torch.allclose(actions, torch.tensor([[1.0, 0.0], [0.0, 1.0]]).expand(5, 2, 2))
    first, second = ctrl.records
    assert (first["attempts"], first["failures_count"], first["ok"]) == (2, 1, True)
    assert (second["attempts"], second["failures_json"], second["ok"]) == (3, 3, False)
    assert "exactly 2 are needed" in client.calls[1][-1]["content"]
    report = ctrl.report()
    assert report["queries"] == 2 and report["retries"] == 3 and report["failed_queries"] == 1


def test_unreachable_server_stops_the_flight_cleanly(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once the socket closes
    out = tmp_path / "fly"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "fly.py"), "policy=centralized_llm",
         f"llm.base_url=http://127.0.0.1:{port}/v1", "llm.model=m", "llm.timeout_s=5",
         "n_agents=4", "duration=1", f"out_dir={out}", "progress=false"],
        capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode != 0  # subprocess.run's timeout fails the test on a hang
    assert "flight stopped: the LLM server at" in proc.stderr and "cannot be reached" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert "cannot be reached" in json.loads((out / "metrics.json").read_text())["error"]


# ----------------------------------------------------------------------------- real server
# (the smollm2_server fixture is in conftest.py)
@pytest.mark.slow
def test_controller_flies_against_a_real_local_server(smollm2_server, tmp_path):
    url, folder = smollm2_server
    out = tmp_path / "fly"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "fly.py"), "policy=centralized_llm",
         f"llm.base_url={url}", f"llm.model={folder}", f"llm.tokenizer={folder}",
         "llm.control_every=5", "llm.max_retries=1", "llm.max_tokens=48",
         "n_agents=2", "duration=1", f"out_dir={out}", "progress=false"],
        capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((out / "metrics.json").read_text())
    llm = result["llm"]
    assert llm["queries"] == 2  # t = 0 and 0.5 s at control_every = 5
    rows = (out / "llm_queries.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("time,fleet,n_agents,attempts")
    assert llm["mean_latency_s"] > 0 and llm["mean_prompt_tokens"] > 50
    assert llm["mean_completion_tokens"] > 0
    # every attempt either parsed or failed for a named reason
    attempts = llm["retries"] + llm["queries"]
    failures = sum(llm[f"failures_{k}"] for k in ("json", "schema", "count", "value"))
    assert failures == attempts - (llm["queries"] - llm["failed_queries"])
    assert result["summary"]["n_agents"] == 2 and (out / "headline.png").is_file()


@pytest.mark.slow
def test_controller_times_out_instead_of_hanging(smollm2_server):
    url, folder = smollm2_server
    config = LLMControllerConfig(base_url=url, model=folder, timeout_s=0.05, max_tokens=200)
    ctrl = CentralizedLLMController(config=config, schedule=make_schedule(command="go east"),
                                    n_agents=4, a_max=5.0, dt=0.1)
    env = build_env(n_agents=4, batch_size=1)
    with pytest.raises(LLMUnavailable, match="did not answer within llm.timeout_s=0.05 s"):
        env.rollout(2, ctrl, break_when_any_done=False)
