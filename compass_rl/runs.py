"""A training run's folder and settings: what a run may start with, what a resume may
change, and the config record written once a run is accepted."""

import sys
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from compass_rl.errors import ConfigError
from compass_rl.io import write_text_atomic

#: Settings a resumed run may change (a moved run folder included): they steer no training step (``train.epochs`` changes
#: the schedule explicitly, see :func:`plan_resumed_schedule`).
RESUME_MAY_CHANGE = ("resume", "progress", "out_dir", "train.epochs", "logger.")

#: Counts of a training run that must be at least 1.
COUNTS = ("train.epochs", "train.updates_per_epoch", "checkpoint.every", "eval.every",
          "env.fleets", "env.reason_every", "buffer.capacity", "buffer.batch_slices",
          "buffer.slice_reasoning_steps", "eval.n_agents", "traces.k")


def check_counts(cfg: DictConfig) -> None:
    """Refuse a count below 1 (``train.epochs=0`` would train nothing and save nothing)."""
    for key in COUNTS:
        value = OmegaConf.select(cfg, key)
        if value is not None and (not isinstance(value, int) or value < 1):
            raise ConfigError(f"{key}={value} must be a whole number of at least 1")
    sizes = list(cfg.env.team_sizes)
    if not sizes or any(not isinstance(n, int) or n < 1 for n in sizes):
        raise ConfigError(f"env.team_sizes={sizes} must list fleet sizes of at least 1 robot")


def _flatten(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out |= _flatten(v, f"{prefix}{k}.")
        return out
    return {prefix[:-1]: tree}


def resume_changes(saved: dict, now: dict) -> list[str]:
    """The settings ``now`` changes against a checkpoint's ``saved`` config, as
    ``key: old -> new``, leaving out :data:`RESUME_MAY_CHANGE`."""
    old, new = _flatten(saved), _flatten(now)
    changed = []
    for key in sorted(set(old) | set(new)):
        if any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUME_MAY_CHANGE):
            continue
        if old.get(key) != new.get(key):
            changed.append(f"{key}: {old.get(key)!r} -> {new.get(key)!r}")
    return changed


def check_resumed_epochs(*, done: int, epochs: int, planned: int) -> None:
    """Refuse a resume whose ``train.epochs`` (``planned`` in the run) cannot be honoured.

    Raises:
        ConfigError: ``epochs`` is below ``done``, or it changes a finished schedule.
    """
    if epochs == planned:
        return
    if epochs < done:
        raise ConfigError(f"train.epochs={epochs} is below the {done} epochs the checkpoint "
                          "has trained: resume with train.epochs >= that")
    if done >= planned:
        raise ConfigError(f"the run finished its {planned} epochs and its learning rate is 0: "
                          "start a new out_dir with init_from=<its checkpoint> to train on")


def plan_resumed_schedule(optimizer, *, done: int, epochs: int, planned: int,
                          updates_per_epoch: int):
    """A cosine schedule for a resumed run whose ``train.epochs`` changed from ``planned``
    to ``epochs`` after ``done`` epochs: the learning rate anneals from where it is to 0
    over the remaining updates, so it never rises."""
    check_resumed_epochs(done=done, epochs=epochs, planned=planned)
    for group in optimizer.param_groups:
        group["initial_lr"] = group["lr"]
    remaining = max(1, (epochs - done) * updates_per_epoch)
    lr = optimizer.param_groups[0]["lr"]
    print(f"train.epochs {planned} -> {epochs}: the learning rate anneals from {lr:.3g} to 0 "
          f"over the remaining {remaining} updates", file=sys.stderr)
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=remaining)


def claim_run_folder(out_dir: Path, cfg: DictConfig, *, resumed: bool) -> None:
    """Write the accepted run's config into ``out_dir/.hydra`` (hydra itself writes nothing
    into run folders): ``config.yaml`` and ``overrides.yaml`` of a new run, and nothing on a
    resume, so a refused or failed command leaves the folder as it was."""
    if resumed:
        return
    from hydra.core.hydra_config import HydraConfig

    folder = out_dir / ".hydra"
    folder.mkdir(parents=True, exist_ok=True)
    write_text_atomic(folder / "config.yaml", OmegaConf.to_yaml(cfg))
    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    write_text_atomic(folder / "overrides.yaml", OmegaConf.to_yaml(overrides))

