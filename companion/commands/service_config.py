"""The ``[service]`` section of ``companion run --config FILE``: the connection and every option of
``companion run``, so that the service runs from its configuration file alone (a systemd unit, no
shell: ``companion service-unit``).

The file is the same TOML file whose ``[vehicle]``, ``[estimator]`` and ``[planner]`` sections set
the algorithm's parameters (``companion.core.config`` reads those; it never sees ``[service]``)::

    [service]
    connect = "udpin:0.0.0.0:14550"     # --connect
    name = "rover1"                     # --name
    laps = 1                            # --laps
    on_complete = "continue"            # --on-complete
    fence_margin = 1.0                  # --fence-margin
    log_dir = "/var/lib/boundary-companion/logs"
    fence = true                        # false = --no-fence
    quiet = true

    [estimator]
    n_particles = 2000

Keys are the options' long names without the dashes, written with ``_`` or ``-`` (``on_complete``,
``fence_margin``); a switch that turns something off (``--no-fence``, ``--no-realtime``,
``--no-statustext``, ``--no-mission``, ``--no-log``, ``--no-zenoh``) is written as the thing it
turns off, true or false (``fence = false``; ``no_log = true`` also works). Values are checked as the
command line checks them (type, choices, range); an unknown key or a wrong type is one error naming
``service.<key>``, exit code 2. An option given on the command line wins over the file.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from companion.core.config import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SECTION = "service"
# options that make no sense in a file the service reads itself
NOT_IN_FILE = frozenset({"help", "config"})


def read_file(path: str | Path) -> dict[str, Any]:
    """The whole TOML file as a dict (ConfigError naming the file when unreadable or not TOML)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read file: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None


def split(data: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the parameter sections for ``companion.core.config.from_dict``, the ``[service]`` table)."""
    params = {k: v for k, v in data.items() if k != SECTION}
    service = data.get(SECTION, {})
    if not isinstance(service, Mapping):
        raise ConfigError(SECTION, "must be a table ([service])")
    return params, dict(service)


def _keys(parser: argparse.ArgumentParser) -> dict[str, tuple[argparse.Action, bool]]:
    """key -> (action, invert): every option's dest and long name (``_`` for ``-``)."""
    out: dict[str, tuple[argparse.Action, bool]] = {}
    for a in parser._actions:
        if a.dest in NOT_IN_FILE or a.dest.startswith("_") or not a.option_strings:
            continue
        flag = isinstance(a, (argparse._StoreTrueAction, argparse._StoreFalseAction))
        out.setdefault(a.dest, (a, False))
        for opt in a.option_strings:
            if opt.startswith("--"):
                key = opt[2:].replace("-", "_")
                # "--no-fence" (dest fence): no_fence = true means fence = false
                out.setdefault(key, (a, flag and key != a.dest))
    return out


def _value(key: str, a: argparse.Action, invert: bool, v: Any) -> Any:
    where = f"{SECTION}.{key}"
    if isinstance(a, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        if not isinstance(v, bool):
            raise ConfigError(where, f"must be true or false, got {v!r}")
        # the key names the thing (fence = false) or the switch that turns it off (no_fence = true)
        return (not v) if invert else v
    if isinstance(a, argparse._AppendAction):
        items = v if isinstance(v, list) else [v]
        return [_scalar(where, a, x) for x in items]
    return _scalar(where, a, v)


def _scalar(where: str, a: argparse.Action, v: Any) -> Any:
    t = a.type
    if isinstance(v, bool) or isinstance(v, (list, dict)):
        raise ConfigError(where, f"must be a {'number' if t in (int, float) else 'string'}, got {v!r}")
    if t is float:
        if not isinstance(v, (int, float)):
            raise ConfigError(where, f"must be a number, got {v!r}")
        out: Any = float(v)
    elif t is int:
        if not isinstance(v, int):
            raise ConfigError(where, f"must be an integer, got {v!r}")
        out = int(v)
    else:
        if not isinstance(v, str):
            raise ConfigError(where, f"must be a string, got {v!r}")
        out = t(v) if callable(t) else v
    if a.choices is not None and out not in a.choices:
        raise ConfigError(where, f"must be one of {', '.join(map(str, a.choices))}, got {out!r}")
    return out


def explicit_dests(add_arguments, argv: Sequence[str]) -> set[str]:
    """The dests given on the command line ``argv`` (the subcommand's arguments), found by parsing
    them with every default suppressed."""
    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    for a in p._actions:
        a.default = argparse.SUPPRESS
    try:
        ns, _ = p.parse_known_args(list(argv))
    except SystemExit:  # pragma: no cover - the real parse already succeeded
        return set()
    return set(vars(ns))


def apply(args: argparse.Namespace, service: Mapping[str, Any], add_arguments, argv: Sequence[str]) -> list[str]:
    """Set ``args`` from the ``[service]`` table where the command line did not give the option.
    Returns the keys applied. Raises ConfigError on an unknown key or a bad value."""
    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    keys = _keys(p)
    given = explicit_dests(add_arguments, argv)
    applied = []
    for raw, v in service.items():
        key = str(raw).replace("-", "_")
        if key == "laps":
            key = "follow_laps"  # --laps's dest
        if key not in keys:
            known = sorted(k for k in keys if k != "follow_laps")
            raise ConfigError(f"{SECTION}.{raw}", f"unknown option (known: {', '.join(known)})")
        a, invert = keys[key]
        value = _value(str(raw), a, invert, v)
        if a.dest not in given:
            setattr(args, a.dest, value)
            applied.append(str(raw))
    return applied
