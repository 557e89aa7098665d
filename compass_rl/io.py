"""Atomic file writes: a crash leaves the old file or the new one, never half of one."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temp file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: str | Path, obj) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


@contextmanager
def staged_folder(out_dir: str | Path, *, replaces: tuple[str, ...] = ()):
    """Write into a fresh folder beside ``out_dir``; on success its entries replace those of
    ``out_dir`` (each by a rename), and so do ``replaces``: names of an earlier result the
    new one removes even where it does not write them. A failure, an interrupt or a kill
    leaves ``out_dir`` as it was. Folders a killed run left beside it are removed.

    Yields:
        The staging folder.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.parent.glob(f".{out_dir.name}.partial-*"):
        pid = stale.name.rsplit("-", 2)[-2]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    stage = Path(tempfile.mkdtemp(dir=out_dir.parent,
                                  prefix=f".{out_dir.name}.partial-{os.getpid()}-"))
    try:
        yield stage
        out_dir.mkdir(exist_ok=True)
        trash = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.old-"))
        for name in sorted(set(replaces) | {p.name for p in stage.iterdir()}):
            if (out_dir / name).exists():
                os.replace(out_dir / name, trash / name)
            if (stage / name).exists():
                os.replace(stage / name, out_dir / name)
        shutil.rmtree(trash, ignore_errors=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
