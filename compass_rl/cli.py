"""What every recipe does before its heavy imports, and how it hands back its result.

:func:`preflight` runs first in each recipe (``python recipes/<name>.py ...``), with hydra
and omegaconf only, so a misspelt key or ``--help`` is answered in about a second:

- ``--help`` prints each key the recipe reads, with its value and its yaml comment, and the
  config groups a user chooses from (hydra's own groups and the schemas hidden);
- an override whose key the config does not hold is refused in one line with the closest
  key (``unknown key n_agent: did you mean n_agents?``), and so is a ``+key`` that would add
  a key no code reads;
- stdout is handed to stderr for the rest of the run (file descriptor 1 itself, so that
  library chatter and subprocesses follow), and :func:`emit_result` writes the recipe's one
  machine-readable JSON line to the real stdout.
"""

from __future__ import annotations

import difflib
import json
import os
import re
import sys
import textwrap
from pathlib import Path
from typing import Callable

from compass_rl.errors import EXIT_REFUSED, one_line

#: Hydra options that take a value (``--config-name fly`` or ``--config-name=fly``).
_VALUED = {"--config-name", "-cn", "--config-path", "-cp", "--config-dir", "-cd", "--cfg", "-c",
           "--package", "-p", "--experimental-rerun", "--info", "-i"}
#: Hydra options whose printout is the run's output (the config, hydra's help, completion).
_PRINTS = {"--cfg", "-c", "--info", "-i", "--hydra-help", "--shell-completion", "-sc",
           "--version", "--resolve"}
#: The config group the typed schemas are stored under (:mod:`compass_rl.conf.schemas`).
SCHEMAS = "compass_schema"
#: Config groups of hydra and of the schemas: never a user's choice, never listed.
_INTERNAL_GROUPS = re.compile(rf"^(hydra|{SCHEMAS})(/|$)")
#: The config groups every recipe shares (``pkg://compass_rl.conf``).
CONF = Path(__file__).resolve().parent / "conf"
#: The real stdout once :func:`preflight` has handed fd 1 to stderr (None: not handed).
_RESULT_FD: int | None = None


def preflight(script: str, config_path: str, config_name: str, *,
              checks: tuple[Callable, ...] = ()) -> None:
    """Answer ``--help`` and refuse unknown keys (and what ``checks`` refuse) before the
    recipe imports torch, then send everything the run prints to stderr
    (:func:`emit_result` prints the result).

    Args:
        script: the recipe's ``__file__``.
        config_path: its hydra ``config_path``, relative to the script.
        config_name: its default ``config_name``.
        checks: functions of the composed config that raise ``ValueError`` on a setting the
            recipe refuses (the recipe runs them again; a sweep is checked there only).
    """
    argv = sys.argv[1:]
    config_dir = (Path(script).resolve().parent / config_path)
    name, overrides, flags = _split_argv(argv, config_name)
    if not {"--config-path", "-cp", "--config-dir", "-cd"} & flags:  # a user's own config
        try:
            if flags & {"--help", "-h"}:
                print(help_text(Path(script).name, config_dir, name))
                raise SystemExit(0)
            cfg = check_overrides(config_dir, name, overrides)
            _run_checks(checks, cfg)
        except ValueError as err:
            print(f"error: {one_line(err)}", file=sys.stderr)
            raise SystemExit(EXIT_REFUSED) from None
    if not flags & _PRINTS:
        _hand_stdout_to_stderr()


def _run_checks(checks, cfg) -> None:
    """``checks`` on ``cfg``: a ``ValueError`` is a refusal; anything else (a value the
    untyped config holds in a form the recipe converts) is left to the recipe's own run of
    the same checks."""
    for check in checks if cfg is not None else ():
        try:
            check(cfg)
        except ValueError:
            raise
        except Exception:  # noqa: BLE001 - the recipe checks again and reports it
            return


def run_folder(out_dir: str) -> Path:
    """A recipe's output folder: ``out_dir``, or under ``-m`` each job's own folder
    (``hydra.sweep.dir/<job number>``)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hydra_cfg = HydraConfig.get()
    return Path(hydra_cfg.runtime.output_dir if hydra_cfg.mode == RunMode.MULTIRUN else out_dir)


def emit_result(result: dict) -> None:
    """Print ``result`` as the run's one JSON line on stdout (floats as computed)."""
    line = json.dumps(result) + "\n"
    if _RESULT_FD is None:
        sys.stdout.write(line)
        sys.stdout.flush()
        return
    sys.stdout.flush()
    os.write(_RESULT_FD, line.encode())


def _hand_stdout_to_stderr() -> None:
    global _RESULT_FD
    if _RESULT_FD is not None:
        return
    sys.stdout.flush()
    _RESULT_FD = os.dup(1)
    os.dup2(2, 1)


def _split_argv(argv: list[str], config_name: str) -> tuple[str, list[str], set[str]]:
    """(config name, overrides, hydra flags given) of a recipe's arguments."""
    overrides, flags, k = [], set(), 0
    while k < len(argv):
        arg = argv[k]
        if arg.startswith("-") and not arg.startswith("--") and len(arg) > 2 and "=" in arg:
            overrides.append(arg)  # a negative-number value can look like a flag: not here
        elif arg.startswith("-"):
            flag, _, value = arg.partition("=")
            flags.add(flag)
            if flag in _VALUED and not value and flag not in ("--info", "-i"):
                k += 1
                value = argv[k] if k < len(argv) else ""
            if flag in ("--config-name", "-cn"):
                config_name = value
        else:
            overrides.append(arg)
        k += 1
    return config_name, overrides, flags


def _compose(config_dir: Path, config_name: str, overrides: list[str]):
    """The recipe's config with ``overrides`` (groups only), untyped, with hydra's node; and
    ``{group: its options}`` of the search path."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    conf = CONF
    register_stub_schemas([config_dir, conf])
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = compose(config_name=config_name, return_hydra_config=True,
                      overrides=[*overrides, f"hydra.searchpath=[file://{conf}]"])
    GlobalHydra.instance().clear()
    return cfg, _groups([config_dir, conf])


def _groups(roots: list[Path]) -> dict[str, list[str]]:
    """``{group: its options}``: every folder of yamls under ``roots``, nested ones too."""
    groups: dict[str, set[str]] = {}
    for root in roots:
        for path in root.rglob("*.yaml"):
            if path.parent != root:
                groups.setdefault(path.parent.relative_to(root).as_posix(), set()).add(path.stem)
    return {g: sorted(options) for g, options in groups.items()}


def check_overrides(config_dir: Path, config_name: str, overrides: list[str]):
    """Refuse an override of a key the config lacks (with the closest key) or a ``+key``.

    Returns:
        The config composed with ``overrides`` (None when one is a sweep or malformed, or
        adds config folders with ``hydra.searchpath``: those runs are checked by hydra).

    Raises:
        ValueError: one line naming the override and what to give instead.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException
    from omegaconf import OmegaConf

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except HydraException:
        return None  # hydra names a malformed override itself
    if any(o.key_or_group.startswith("hydra.searchpath") for o in parsed):
        return None  # config groups of the user's own: hydra and the recipe check them
    cfg, groups = _compose(config_dir, config_name, [])
    choices = [o.input_line for o in parsed if o.key_or_group in groups
               and o.type is OverrideType.CHANGE and not o.is_sweep_override()]
    for o in parsed:
        if o.key_or_group in groups and not o.is_sweep_override():
            option = o.value()
            if option is not None and str(option) not in groups[o.key_or_group]:
                raise ValueError(f"{o.input_line} is unknown: choose {o.key_or_group}= one of "
                                 f"{', '.join(groups[o.key_or_group])}")
    if choices:  # the chosen groups' keys
        cfg, _ = _compose(config_dir, config_name, choices)
    known = set(_leaves(OmegaConf.to_container(cfg, resolve=False)))
    for o in parsed:
        key = o.key_or_group
        if key.startswith("hydra.") or key in groups or o.type is OverrideType.DEL:
            continue
        exists = OmegaConf.select(cfg, key, default=_ABSENT) is not _ABSENT
        if o.type is OverrideType.ADD:
            raise ValueError(f"{o.input_line}: the + adds a key, and {key} "
                             + ("is already in the config: drop the +" if exists else
                                "is read by no code" + _did_you_mean(key, known)))
        if not exists:
            raise ValueError(f"unknown key {key}{_did_you_mean(key, known)} (--help lists "
                             "every key)")
    if any(o.is_sweep_override() for o in parsed):
        return None
    return _compose(config_dir, config_name, overrides)[0]


_ABSENT = object()


def _did_you_mean(key: str, known: set[str]) -> str:
    close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
    if not close:  # the last part misspelt under a right prefix
        tails = {k.rsplit(".", 1)[-1]: k for k in known}
        close = [tails[t] for t in difflib.get_close_matches(key.rsplit(".", 1)[-1],
                                                             sorted(tails), n=1, cutoff=0.75)]
    return f": did you mean {close[0]}?" if close else ""


def _leaves(tree, prefix: str = ""):
    """Dotted keys of every node (leaves and the dicts above them), hydra's own left out."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            key = f"{prefix}{k}"
            if key == "hydra":
                continue
            yield key
            yield from _leaves(v, key + ".")


def help_text(script: str, config_dir: Path, config_name: str) -> str:
    """``--help``: the groups a user chooses from, then every key with value and comment."""
    from omegaconf import OmegaConf

    cfg, groups = _compose(config_dir, config_name, [])
    choices = {g: c for g, c in OmegaConf.to_container(cfg.hydra.runtime.choices).items()
               if g in groups and not _INTERNAL_GROUPS.match(g) and "/" not in g}
    comments = _comments(config_dir, config_name, choices)
    tree = OmegaConf.to_container(cfg, resolve=False)
    tree.pop("hydra", None)
    lines = [f"python recipes/{script} [key=value ...]  (config: {config_name}.yaml)", "",
             "groups (group=option; its keys follow as group.key):"]
    for group, choice in sorted(choices.items()):
        lines += _entry(f"{group}={_show(choice)}", comments.get(f"@{group}", ""),
                        f"options: {' | '.join(groups[group])}")
    lines += ["", "keys:"]
    own_first = sorted(_flat(tree), key=lambda kv: kv[0].split(".")[0] in choices)
    for key, value in own_first:
        lines += _entry(f"{key}={_show(value)}", comments.get(key, ""))
    return "\n".join(lines)


def _entry(head: str, comment: str, extra: str = "") -> list[str]:
    body = "; ".join(p for p in (comment, extra) if p)
    wrapped = textwrap.wrap(body, width=96, initial_indent="      ", subsequent_indent="      ")
    return [f"  {head}", *wrapped]


def _show(value) -> str:
    return json.dumps(value) if isinstance(value, (list, bool)) or value is None else str(value)


def _flat(tree, prefix: str = ""):
    for k, v in tree.items():
        if isinstance(v, dict) and v:
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _comments(config_dir: Path, config_name: str, choices: dict) -> dict[str, str]:
    """``{dotted key: its yaml comment}`` from the primary yaml, the configs it includes and
    the chosen group options; ``@group``: the comment of the group's defaults entry."""
    roots = [config_dir, CONF]
    found: dict[str, str] = {}
    files = [(config_dir / f"{config_name}.yaml", "")]
    files += [(root / f"{g}/{c}.yaml", g.replace("/", ".")) for g, c in choices.items()
              for root in roots if c is not None]
    k = 0
    while k < len(files):
        path, prefix = files[k]
        k += 1
        if not path.is_file():
            continue
        text = path.read_text()
        header = re.search(r"^# @package (\S+)", text, re.M)
        if header:
            prefix = "" if header.group(1) in ("_global_", "_here_") else header.group(1)
        for entry, package in re.findall(r"^\s*-\s*([\w/]+)@(_here_|_global_)\s*$", text, re.M):
            files.append((path.parent / f"{entry}.yaml" if not entry.startswith("/")
                          else config_dir / f"{entry[1:]}.yaml", prefix))
            files += [(root / f"{entry}.yaml", prefix) for root in roots]
        for entry in re.findall(r"^\s*-\s*(\w+)\s*$", text, re.M):  # a sibling of the group
            if entry != "_self_":
                files.append((path.parent / f"{entry}.yaml", prefix))
        for key, comment in _yaml_comments(text).items():
            full = key if key.startswith("@") or not prefix else f"{prefix}.{key}"
            found.setdefault(full, comment)
    return found


def _yaml_comments(text: str) -> dict[str, str]:
    """``{dotted key: the comment lines just above it}`` of one yaml file; a defaults entry
    ``- group: option`` gives ``@group``."""
    out, stack, pending = {}, [], []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            if not stripped.startswith("# @package"):
                pending.append(stripped.lstrip("#").strip())
            continue
        entry = re.match(r"^\s*-\s*(?:override\s+)?/?([\w/]+)\s*:", line)
        key = re.match(r"^(\s*)([\w.-]+)\s*:", line)
        if entry and pending:
            out.setdefault(f"@{entry.group(1)}", " ".join(pending))
        elif key:
            indent = len(key.group(1))
            while stack and stack[-1][0] >= indent:
                stack.pop()
            stack.append((indent, key.group(2)))
            if pending:
                out.setdefault(".".join(k for _, k in stack), " ".join(pending))
        pending = []
    return out


def register_stub_schemas(roots) -> None:
    """Store an empty schema under every name the yamls under ``roots`` ask for, so that a
    config composes without importing the modules of the real schemas (hydra's ConfigStore;
    :func:`compass_rl.conf.schemas.register_configs` replaces them with the typed ones)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    entry = re.compile(rf"/{SCHEMAS}/(\w+)@\w+\s*:\s*([\w.-]+)")
    for root in roots:
        for path in Path(root).rglob("*.yaml"):
            for group, name in entry.findall(path.read_text()):
                if f"{name}.yaml" not in store.repo.get(SCHEMAS, {}).get(group, {}):
                    store.store(group=f"{SCHEMAS}/{group}", name=name, node={})
