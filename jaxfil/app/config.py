"""TOML configuration files for the ``jaxfil`` command line.

A configuration file is an alternative to command-line flags: every long option of a subcommand
can be given as a key, with dashes or underscores (``pixel_size = 0.65e-6`` or
``"pixel-size" = 0.65e-6``). Keys may sit at the top level or in a table named after the
subcommand (``[piv]``, ``[fit]``, ...), which wins over the top level; flags given on the command
line win over both. Values are in the same SI units as the flags. Unknown keys are an error, so
that a typo never goes unnoticed.

Example (``run.toml``)::

    pixel_size = 0.65e-6      # m per pixel in the object plane
    dt = 2.0e-3               # s between the two frames of a double frame
    [fit]
    frequencies = [1.0, 3.0, 5.0]
    free = ["height", "bending_modulus", "magnetization"]

This module is I/O only; nothing here is traced by JAX.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["ConfigError", "load_config", "config_for"]


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or holds an unknown or ill-typed key."""


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read a TOML configuration file.

    **Arguments:**
    - `path`: the ``.toml`` file.

    **Returns:** the parsed tables as a dict.

    Raises :class:`ConfigError` (a ``ValueError``) naming the file when it is missing or not valid
    TOML.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"no such configuration file: {path}")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path} is not valid TOML: {err}") from None
    except OSError as err:
        raise ConfigError(f"cannot read configuration file {path}: {err}") from None


def _key(name: str) -> str:
    return name.replace("-", "_")


def config_for(config: Mapping[str, Any], command: str, options: Mapping[str, Iterable[str]],
               source: str = "config") -> dict[str, Any]:
    """The options a configuration gives for one subcommand.

    **Arguments:**
    - `config`: the parsed TOML (see :func:`load_config`).
    - `command`: the subcommand's name; its table overrides top-level keys.
    - `options`: ``{subcommand: option names (argparse dest)}`` for every subcommand. A top-level
      key that only other subcommands know is skipped (one file can serve a whole pipeline); a
      key that no subcommand knows, or a key in ``[command]`` that this one does not, is an error.
    - `source`: the file name, for error messages.

    **Returns:** ``{dest: value}``.

    Raises :class:`ConfigError` for an unknown key.
    """
    known = set(options.get(command, ()))
    everywhere = set().union(*map(set, options.values())) if options else set()
    merged: dict[str, Any] = {}
    unknown = []
    for key, value in config.items():
        if key in options:
            if not isinstance(value, Mapping):
                raise ConfigError(f"{source}: [{key}] must be a table")
            continue
        name = _key(key)
        if name in known:
            merged[name] = value
        elif name not in everywhere:
            unknown.append(key)
    for key, value in config.get(command, {}).items():
        name = _key(key)
        if name in known:
            merged[name] = value
        else:
            unknown.append(f"[{command}] {key}")
    if unknown:
        raise ConfigError(f"{source}: unknown option(s) for 'jaxfil {command}': "
                          f"{', '.join(unknown)} (known: {', '.join(sorted(known))})")
    return merged
