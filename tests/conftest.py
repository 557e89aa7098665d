"""Shared fixtures: small envs, the expert, and a local LLM server."""

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import torch

from compass_rl.config import EnvConfig, ExpertConfig
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.evaluation.flight import make_expert


def build_env(n_agents=16, batch_size=2, command="go east", **kwargs):
    """A native env with one command; extra kwargs go to EnvConfig."""
    return make_env(config=EnvConfig(n_agents=n_agents, batch_size=batch_size, **kwargs),
                    schedule=make_schedule(command=command))


@pytest.fixture
def small_env():
    return build_env()


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(2)


def expert_for(env):
    return make_expert(config=ExpertConfig(), env_config=env.config)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def smollm2_server(tmp_path_factory):
    """``transformers serve`` of the embedded SmolLM2 on 127.0.0.1 (a free port); the whole
    process group is stopped afterwards."""
    from compass_rl.language.engines import engine_config, engine_folder

    folder = str(engine_folder(engine_config("smollm2")))
    port = _free_port()
    cli = Path(sys.executable).with_name("transformers")
    log = tmp_path_factory.mktemp("serve") / "serve.log"  # a file: a full pipe would block it
    with open(log, "wb") as sink:
        proc = subprocess.Popen([str(cli), "serve", folder, "--host", "127.0.0.1", "--port",
                                 str(port), "--device", "cpu", "--log-level", "warning"],
                                stdout=subprocess.DEVNULL, stderr=sink, start_new_session=True,
                                env={**os.environ, "HF_HUB_OFFLINE": "1"})
    url = f"http://127.0.0.1:{port}/v1"
    try:
        deadline = time.time() + 240
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"transformers serve exited: {log.read_text()[-2000:]}")
            try:
                with urllib.request.urlopen(f"{url}/models", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.time() > deadline:
                raise RuntimeError("transformers serve did not start within 240 s")
            time.sleep(1)
        yield url, folder
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


MANUAL = [Path(__file__).resolve().parents[1] / "README.md",
          *sorted((Path(__file__).resolve().parents[1] / "docs").glob("*.md"))]


@pytest.fixture(scope="session")
def wheel_names(tmp_path_factory) -> list[str]:
    """The files of the project's wheel, built once per test session."""
    import zipfile

    folder = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel",
                           str(Path(__file__).resolve().parents[1]), "--no-deps",
                           "--no-build-isolation", "-q", "-w", str(folder)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return zipfile.ZipFile(next(folder.glob("compass_rl-*.whl"))).namelist()


def manual_text() -> str:
    """README.md and every docs/ page, one after the other (the commands the tests run are
    looked up across all of them)."""
    return "\n".join(p.read_text() for p in MANUAL)
