"""Checkpoints of a training run: atomic files, the last two kept, nothing unpickled.

A run folder's ``checkpoints/`` holds::

    last.pt                      the newest checkpoint (torch file, read with weights_only=True)
    previous.pt                  the one before it
    buffer-<epoch>/rank<r>/      the replay buffers of each of them (one folder per checkpoint)
        N<n>.safetensors         one team size's buffer: tensors and JSON metadata, no pickle
        state.pt                 a rank's RNG state (ranks other than 0; weights_only=True)

``last.pt`` is replaced by an atomic rename, after the buffers it names are written, so a
kill at any point leaves at least one complete checkpoint. A ``last.pt`` that cannot be read
(truncated, emptied, overwritten) falls back to ``previous.pt``.
"""

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from tensordict import TensorDict, TensorDictBase
from torchrl.checkpoint import GlobalRNGState

from compass_rl.errors import CheckpointError, one_line
from compass_rl.log import get_logger
from compass_rl.distributed import barrier

log = get_logger(__name__)

LAST, PREVIOUS = "last.pt", "previous.pt"
BUFFER_FORMAT = "compass_rl.buffer/1"
#: What every run checkpoint written by recipes/dagger_bc.py holds.
RUN_KEYS = ("fingerprint", "epoch", "policy", "config")


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """``torch.save`` through a temp file and a rename: a crash keeps the previous file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def flat_config(tree, prefix: str = "") -> dict:
    """A nested config as ``{"train.lr": 0.001, ...}`` (lists stay values)."""
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out |= flat_config(v, f"{prefix}{k}.")
        return out
    return {prefix[:-1]: tree}


def fingerprint_changes(theirs: dict, ours: dict, *, shown: int = 6) -> str:
    """The keys two fingerprints differ in, down to the leaves, as ``key: theirs -> ours``
    (the first ``shown``, then how many more)."""
    old, new = flat_config(theirs), flat_config(ours)
    diff = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new))
            if old.get(k) != new.get(k)]
    more = f" and {len(diff) - shown} more" if len(diff) > shown else ""
    return ", ".join(diff[:shown]) + more


#: Where a run config written before the ``model`` and ``backbone`` groups keeps each setting
#: now: ``(section, key) -> dotted path`` (None: the setting is gone).
_MOVED = {("train", "feedback_hidden"): "model.feedback.hidden",
          ("train", "feedback_rest"): "model.feedback.rest",
          ("train", "goal_tokens"): "model.goal.tokens", ("train", "goal_init"): "model.goal.init",
          ("train", "deep_goal"): "model.goal.deep",
          ("train", "reader_hidden"): "model.reader.hidden",
          ("train", "reader_anchors"): "model.reader.anchors",
          ("train", "aux_weight"): "loss.aux_weight",
          ("train", "reader_kl_weight"): "loss.reader_kl_weight",
          ("train", "replay_z"): "loss.replay_z",
          ("train", "reader_pretrain_steps"): "pretrain.steps", ("train", "reader_lr"): "pretrain.lr",
          ("train", "fold_steps"): "pretrain.fold_steps",
          **{("train", k): None for k in ("reader_schedule", "reader_warn_loss", "fold_reader",
                                          "fold_hidden", "fold_schedule", "fold_noise",
                                          "fold_mix", "fold_target", "fold_gate",
                                          "freeze_backbone")},
          ("data", "prompts_by_class"): None, ("data", "phrasings_per_fleet"): None,
          ("traces", "mix_prompts"): None, ("dagger", "minimum"): None,
          ("prefix_cache", "budget_gb"): "traces.cache_gb"}


_ABSENT = object()


def upgrade_config(config: dict) -> dict:
    """A checkpoint's run config in today's layout: a config with a ``policy`` section (the
    backbone) and the model's settings under ``train`` gets ``backbone``, ``model``,
    ``loss`` and ``pretrain`` (:data:`_MOVED`; ``train.freeze_backbone=true`` becomes
    ``train.backbone_lr=0``); today's configs are returned as they are."""
    if "backbone" in config or "policy" not in config:
        return config
    old = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    new = {k: v for k, v in old.items() if k not in ("policy", "context", "prefix_cache",
                                                      "distributed")}
    new["backbone"] = old["policy"]
    new["model"] = {"context": old.get("context", "latent")}
    for section in ("train", "data", "traces", "dagger"):
        new[section] = dict(old.get(section, {}))
    if new["train"].get("freeze_backbone"):
        new["train"]["backbone_lr"] = 0.0
    for (section, key), where in _MOVED.items():
        value = (old.get(section) or {}).get(key, _ABSENT)
        new.get(section, {}).pop(key, None)
        if where is None or value is _ABSENT:
            continue
        *parents, leaf = where.split(".")
        node = new
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return new


def load_checkpoint(path: str | Path, *, fingerprint: dict | None = None,
                    expect: tuple[str, ...] = ("policy",)) -> dict:
    """Load a checkpoint (``weights_only=True``), optionally checking its fingerprint.

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        CheckpointError: the file is not a readable checkpoint holding ``expect``, or it was
            written by another engine, backbone, stage or config.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}: train first (recipes/dagger_bc.py) "
                                "or pass the path of a saved one")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated, empty, random bytes, text, or a pickle of objects
        reason = "empty file" if path.stat().st_size == 0 else one_line(err).split(". ")[0]
        raise CheckpointError(f"{path} is not a readable checkpoint ({reason[:160]}): pass "
                              "a checkpoint written by recipes/dagger_bc.py") from None
    missing = [k for k in expect if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path} is a torch file but not a compass_rl checkpoint (no "
                              f"{missing}): pass a checkpoint written by recipes/dagger_bc.py")
    if isinstance(state.get("config"), dict):
        state["config"] = upgrade_config(state["config"])
    if isinstance(state.get("fingerprint"), dict) and "policy" in state["fingerprint"]:
        state["fingerprint"] = {"backbone" if k == "policy" else k: v
                                for k, v in state["fingerprint"].items()}
    if fingerprint is not None and state.get("fingerprint") != fingerprint:
        raise CheckpointError(f"checkpoint {path} was written with different settings: "
                              f"{fingerprint_changes(state.get('fingerprint', {}), fingerprint)}"
                              "; resume with the same config, or use a new out_dir (nothing "
                              "was overwritten)")
    return state


def rng_state() -> dict:
    """Python's, NumPy's, torch's and every initialised accelerator's global RNG state."""
    return GlobalRNGState().state_dict()


def set_rng_state(state: dict) -> None:
    GlobalRNGState().load_state_dict(state)


# ---------------------------------------------------------------------------- buffers


def save_buffer(buffer, path: str | Path) -> Path:
    """Write a replay buffer's content and writer position as one safetensors file."""
    path = Path(path)
    storage = buffer.storage
    n = len(storage)
    tensors, key_list, nested = {}, [], []
    if n:
        data = storage[:n]
        for key, value in data.items(include_nested=True):
            key = (key,) if isinstance(key, str) else tuple(key)
            if isinstance(value, TensorDictBase):  # a namespace and its batch shape
                nested.append([list(key), list(value.batch_size)])
            else:
                key_list.append(list(key))
                tensors["/".join(key)] = value.contiguous()
    writer = buffer.writer.state_dict()
    meta = {"format": BUFFER_FORMAT, "len": str(n), "keys": json.dumps(key_list),
            "nested": json.dumps(nested),
            "writer": json.dumps({"_cursor": int(writer["_cursor"]),
                                  "_write_count": int(writer["_write_count"])})}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return path


def _read_buffer(path: Path, *, tensors: bool = True) -> tuple[dict, dict]:
    """The metadata and (``tensors``) the tensors of a buffer file; opening it checks that
    the file is complete."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if meta.get("format") != BUFFER_FORMAT:
                raise CheckpointError(f"{path} is not a compass_rl buffer file")
            data = {k: f.get_tensor(k) for k in f.keys()} if tensors else {}
        return meta, data
    except (SafetensorError, OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path} is not a readable buffer ({one_line(err)[:160]})") from None


def check_buffer(path: str | Path) -> None:
    """Raise :class:`CheckpointError` unless ``path`` is a complete buffer file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path} is missing")
    _read_buffer(path, tensors=False)


def load_buffer(buffer, path: str | Path) -> None:
    """Refill an empty replay buffer from :func:`save_buffer`'s file."""
    path = Path(path)
    meta, tensors = _read_buffer(path)
    n = int(meta["len"])
    if n:
        keys = [tuple(k) for k in json.loads(meta["keys"])]
        data = TensorDict({}, batch_size=[n])
        for key, shape in sorted(json.loads(meta["nested"]), key=lambda e: len(e[0])):
            data.set(tuple(key), TensorDict({}, batch_size=shape))
        for key in keys:
            data.set(key, tensors["/".join(key)])
        buffer.storage.set(torch.arange(n), data)
    buffer.writer.load_state_dict(json.loads(meta["writer"]))


# ------------------------------------------------------------------ a run's checkpoints


class RunCheckpoints:
    """The last two checkpoints of a run folder and the buffers each of them names.

    Args:
        folder: ``<out_dir>/checkpoints``.
        rank_dir: this process's sub-folder of a buffer folder (``rank<r>``).
    """

    def __init__(self, folder: str | Path, *, rank_dir: str = "rank0"):
        self.folder = Path(folder)
        self.rank_dir = rank_dir
        self.kept: list[str] = []  # buffer folders of previous.pt and last.pt, oldest first
        self.last_readable = True

    @property
    def last(self) -> Path:
        return self.folder / LAST

    def exists(self) -> bool:
        return self.last.exists() or (self.folder / PREVIOUS).exists()

    def buffer_folder(self, name: str) -> Path:
        return self.folder / name / self.rank_dir

    def resume(self, *, fingerprint: dict, team_sizes) -> dict:
        """The newest complete checkpoint: ``last.pt``, or ``previous.pt`` when ``last.pt``
        or its buffers cannot be read (said on stderr, with the epochs that costs).

        Raises:
            CheckpointError: neither can be read, or they belong to another config.
        """
        failures = []
        for name in (LAST, PREVIOUS):
            path = self.folder / name
            if not path.exists():
                failures.append(f"{path} is missing")
                continue
            try:
                state = load_checkpoint(path, fingerprint=fingerprint, expect=RUN_KEYS)
                for n in team_sizes:
                    check_buffer(self.buffer_folder(state["buffer_dir"]) / f"N{n}.safetensors")
            except CheckpointError as err:
                if "different" in str(err):  # another config: a refusal, not a fallback
                    raise
                failures.append(one_line(err))
                continue
            if failures:
                lost = self._newest_epoch() - state["epoch"]
                log.warning(f"warning: {failures[0]}; resuming from {path} at epoch "
                            f"{state['epoch']} ({max(lost, 0)} epoch(s) trained again)")
            self.last_readable = name == LAST
            older = sorted(p.name for p in self.folder.glob("buffer-*")
                           if p.name < state["buffer_dir"])
            self.kept = [*older[-1:], state["buffer_dir"]] if name == LAST else [state["buffer_dir"]]
            return state
        raise CheckpointError(f"no readable checkpoint in {self.folder}: {'; '.join(failures)}; "
                              "start a new out_dir (nothing was changed)")

    def _newest_epoch(self) -> int:
        epochs = [int(p.name.split("-")[1]) for p in self.folder.glob("buffer-*")
                  if p.name.split("-")[1].isdigit()]
        return max(epochs, default=0)

    def commit(self, state: dict) -> None:
        """Make ``state`` (whose buffers are written) ``last.pt``; the old one becomes
        ``previous.pt``; buffer folders of older checkpoints are removed."""
        staged = save_checkpoint(self.folder / f".{LAST}.next", state)
        if self.last.exists() and self.last_readable:
            os.replace(self.last, self.folder / PREVIOUS)
        os.replace(staged, self.last)
        if self.last_readable:
            self.kept = self.kept[-1:]
        self.last_readable = True
        self.kept = [*self.kept, state["buffer_dir"]]
        for old in self.folder.glob("buffer-*"):
            if old.name not in self.kept:
                shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------ a training run's state


class TrainingState:
    """Everything a training run's checkpoint restores: the weights, optimiser and schedule
    (in ``trainer``), β, the data generator, the global RNG, the collectors' trajectory
    counters and the replay buffers.

    Every rank writes its buffers and RNG state into ``buffer-<epoch>/rank<r>``; rank 0's
    atomic rename of ``last.pt``, after all of them, is what commits a checkpoint.

    Args:
        checkpoints: the run's :class:`RunCheckpoints`.
        distributed: the :class:`~compass_rl.distributed.DistInfo` of this process.
    """

    def __init__(self, *, checkpoints: RunCheckpoints, policy, trainer, beta,
                 generator: torch.Generator, collectors: dict, buffers: dict, distributed):
        self.checkpoints, self.policy, self.trainer, self.beta = (checkpoints, policy, trainer,
                                                                  beta)
        self.generator, self.collectors, self.buffers = generator, collectors, buffers
        self.distributed = distributed

    def save(self, epoch: int, **record) -> None:
        """Checkpoint after ``epoch`` epochs; ``record`` (fingerprint, config, ...) goes into
        ``last.pt`` beside the state."""
        name = f"buffer-{epoch:05d}"
        folder = self.checkpoints.buffer_folder(name)
        for n, b in self.buffers.items():
            save_buffer(b, folder / f"N{n}.safetensors")
        local = {"generator": self.generator.get_state(), "rng": rng_state(),
                 "next_traj": {str(n): c.next_traj for n, c in self.collectors.items()}}
        main = self.distributed.is_main
        if not main:
            save_checkpoint(folder / "state.pt", local)
        barrier(self.distributed)
        if main:
            t = self.trainer
            self.checkpoints.commit({
                **record, "epoch": epoch, "policy": self.policy.state_dict(),
                "optimizer": t.optimizer.state_dict(), "scheduler": t.scheduler.state_dict(),
                "beta": self.beta.state_dict(), **local, "buffer_dir": name})
        barrier(self.distributed)

    def restore(self, resumed: dict) -> int:
        """Load the checkpoint ``resumed`` (rank 0's ``last.pt``; the other ranks read their
        own RNG state beside their buffers); returns the epochs it had trained."""
        t = self.trainer
        self.policy.load_state_dict(resumed["policy"])
        t.optimizer.load_state_dict(resumed["optimizer"])
        t.scheduler.load_state_dict(resumed["scheduler"])
        self.beta.load_state_dict(resumed["beta"])
        folder = self.checkpoints.buffer_folder(resumed["buffer_dir"])
        local = resumed if self.distributed.is_main else load_checkpoint(
            folder / "state.pt", expect=("generator", "rng"))
        self.generator.set_state(local["generator"])
        set_rng_state(local["rng"])
        for n, c in self.collectors.items():
            c.next_traj = local["next_traj"][str(n)]
            load_buffer(self.buffers[n], folder / f"N{n}.safetensors")
        return int(resumed["epoch"])
