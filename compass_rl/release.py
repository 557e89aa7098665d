"""Released weights: a trained policy's learned parameters with a manifest that vouches for them.

A release folder holds::

    policy.pt        the flown stage's weights and resolved config (no optimiser state, no
                     buffers; read with weights_only=True)
    manifest.json    what trained them and what they measure: the engine and its identity,
                     the resolved config, the command, commit, hardware and wall time, the
                     test-flight metrics, and the SHA-256 of policy.pt
    metrics.json     the test flights, flight by flight (recipes/compare_runs.py reads it)

The project ships its releases under ``compass_rl/weights/<name>/``; ``checkpoint=<name>``
names one in ``fly.py``, ``live.py`` and ``evaluate.py`` (``compass``, the default, is the
released COMPASS policy). Loading recomputes the SHA-256, compares the engine's identity and
(for an embedded GGUF engine) the SHA-256 of its file, and refuses any mismatch in one line.
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import torch

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint, save_checkpoint
from compass_rl.errors import CheckpointError
from compass_rl.io import write_json_atomic
from compass_rl.precision import cpu_bf16_units
from compass_rl.config import dataclass_from_mapping
from compass_rl.language.engines import EngineConfig, gguf_path

FORMAT = "compass_rl.release/1"
WEIGHTS, MANIFEST, METRICS = "policy.pt", "manifest.json", "metrics.json"
#: The releases the package ships, by name.
RELEASES = Path(__file__).resolve().parent / "weights"


def sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def engine_file(engine_cfg: dict) -> Path | None:
    """The weights file an embedded GGUF engine loads (None for other kinds)."""
    if engine_cfg.get("kind") != "gguf":
        return None

    return gguf_path(dataclass_from_mapping(EngineConfig, engine_cfg))


def engine_identity(engine_cfg: dict) -> dict:
    """What names an engine in a manifest: its config's identity fields and, for an embedded
    GGUF engine, the SHA-256 of its weights file."""
    ident = {k: engine_cfg.get(k) for k in ("name", "kind", "source", "gguf_file")
             if engine_cfg.get(k) is not None}
    path = engine_file(engine_cfg)
    if path is not None:
        ident["file_sha256"] = sha256(path)
    return ident


def hardware() -> dict:
    """The CPU (model, family/model, the bf16 units torch detects), its cores and the torch
    build."""
    units = cpu_bf16_units()
    info = {"machine": platform.machine(), "cores": torch.get_num_threads(),
            "torch": torch.__version__, "avx512_bf16": "avx512_bf16" in units,
            "amx": "amx" in units,
            "avx2": torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    return info | {"cpu": fields.get("model name"), "cpu_family": fields.get("cpu family"),
                   "cpu_model": fields.get("model")}


def git_commit(folder: Path) -> dict:
    """The checkout's commit and whether its tracked files were unchanged."""
    def git(*args):
        done = subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True)
        return done.stdout.strip() if done.returncode == 0 else None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": git("rev-parse", "HEAD"), "clean": status == ""}


def export_release(run: Path, out: Path, *, command: list[str], stages: dict,
                   code: Path) -> dict:
    """Write the release of run folder ``run`` (its ``checkpoints/last.pt`` and
    ``metrics.json``) into ``out``; ``stages`` is every stage's summary (wall times). Returns
    the manifest."""
    state = load_checkpoint(Path(run) / "checkpoints" / "last.pt", expect=RUN_KEYS)
    out = Path(out)
    save_checkpoint(out / WEIGHTS, {k: state[k] for k in RUN_KEYS})
    metrics = json.loads((Path(run) / "metrics.json").read_text())
    write_json_atomic(out / METRICS, metrics)
    config = state["config"]
    manifest = {
        "format": FORMAT, "weights": WEIGHTS, "sha256": sha256(out / WEIGHTS),
        "bytes": (out / WEIGHTS).stat().st_size, "engine": engine_identity(config["engine"]),
        "command": " ".join(["python", *command]), **git_commit(code),
        "trained": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "hardware": hardware(),
        "wall_s": {name: round(s["wall_s"]) for name, s in stages.items()}
        | {"total": round(sum(s["wall_s"] for s in stages.values()))},
        "metrics": metrics["summary"], "config": config}
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


def release_folder(name_or_path: str | Path) -> Path | None:
    """The release folder ``name_or_path`` names (a shipped release's name, or a folder with
    a manifest); None when it names a plain checkpoint file."""
    path = Path(name_or_path)
    if "/" not in str(name_or_path) and (RELEASES / str(name_or_path) / MANIFEST).is_file():
        return RELEASES / str(name_or_path)
    if path.is_dir() and (path / MANIFEST).is_file():
        return path
    if path.name == MANIFEST and path.is_file():
        return path.parent
    return None


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """The checkpoint file to load for ``name_or_path``: a release's verified weights, or a
    run checkpoint's path as given.

    Raises:
        CheckpointError: a release whose weights or engine do not match its manifest.
    """
    folder = release_folder(name_or_path)
    if folder is None:
        if "/" not in str(name_or_path) and not Path(name_or_path).exists():
            shipped = sorted(p.parent.name for p in RELEASES.glob(f"*/{MANIFEST}"))
            raise CheckpointError(f"checkpoint={name_or_path!r} is neither a file nor a release: "
                                  f"name one of {shipped} or give a checkpoint's path")
        return Path(name_or_path)
    return verify_release(folder)


def verify_release(folder: Path) -> Path:
    """Check a release folder against its manifest; returns its weights file.

    Raises:
        CheckpointError: an unreadable manifest, weights whose SHA-256 differs, or an engine
            other than the one they were trained with.
    """
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        weights = folder / manifest["weights"]
        expected, engine = manifest["sha256"], manifest["engine"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{folder / MANIFEST} is not a release manifest ({err}): restore "
                              "it from the release") from None
    if manifest.get("format") != FORMAT:
        raise CheckpointError(f"{folder / MANIFEST} has format {manifest.get('format')!r}, not "
                              f"{FORMAT!r}: use a release written by this version")
    if not weights.is_file() or sha256(weights) != expected:
        raise CheckpointError(f"{weights} does not match the SHA-256 in {folder / MANIFEST}: "
                              "restore the release's files (git checkout) or retrain it")
    config = load_checkpoint(weights, expect=RUN_KEYS)["config"]
    found = engine_identity(config["engine"])
    if found != engine:
        diff = sorted(k for k in set(found) | set(engine) if found.get(k) != engine.get(k))
        raise CheckpointError(f"the engine here differs from the one {folder.name} was trained "
                              f"with in {diff}: install the engine its manifest names "
                              f"({engine.get('name')}, `make install`)")
    return weights


if __name__ == "__main__":  # python -m compass_rl.release <release name or folder>: verify it
    print(resolve_checkpoint(sys.argv[1]))
