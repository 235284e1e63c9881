"""Options of the long-running commands: from flags or a TOML file, checked before any work.

A command declares its options once (:class:`Option`: name, type, default, help, check);
:func:`add_options` turns them into argparse flags (``--name``, with ``-`` for ``_``) plus
``--config FILE.toml``; :func:`resolve` merges defaults < TOML < flags and validates every
value, raising :class:`UsageError` with the option's name and the fix.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rfjax.sweep import log_spaced


class UsageError(ValueError):
    """A bad command-line option or configuration value; reported with exit code 2."""


@dataclass(frozen=True)
class Option:
    name: str  # snake_case; the flag is --name-with-dashes, the TOML key is the name itself
    kind: Callable[[str], Any]  # parses a flag's text; TOML values are checked by `check`
    default: Any
    help: str
    check: Callable[[str, Any], Any] | None = None  # the cleaned value, or a ValueError naming the flag

    @property
    def flag(self) -> str:
        return flag(self.name)


def flag(name: str) -> str:
    """The flag of an option or a library parameter: ``gamma_max`` -> ``--gamma-max``."""
    return "--" + name.replace("_", "-")


def add_options(parser: argparse.ArgumentParser, options: list[Option]) -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="read options from a TOML file (flags override it)")
    for opt in options:
        if opt.kind is bool:
            parser.add_argument(opt.flag, action="store_true", default=None, help=opt.help)
        else:
            parser.add_argument(
                opt.flag,
                type=str,
                default=None,
                metavar=opt.name.upper(),
                help=f"{opt.help} (default: {_show(opt.default)})",
            )


def resolve(args: argparse.Namespace, options: list[Option]) -> dict[str, Any]:
    """Final option values: defaults, then the TOML file, then flags; every one checked."""
    values = {opt.name: opt.default for opt in options}
    by_name = {opt.name: opt for opt in options}
    if getattr(args, "config", None):
        for key, value in _read_toml(args.config).items():
            if key not in by_name:
                known = ", ".join(sorted(by_name))
                raise UsageError(f"--config {args.config}: unknown key {key!r}; known keys: {known}")
            values[key] = value
    for opt in options:
        text = getattr(args, opt.name, None)
        if text is None:
            continue
        if opt.kind is bool:
            values[opt.name] = True
            continue
        try:
            values[opt.name] = opt.kind(text)
        except (TypeError, ValueError) as err:
            raise UsageError(f"{opt.flag}: cannot read {text!r} ({err})") from None
    for opt in options:
        if opt.check is not None:
            try:
                values[opt.name] = opt.check(opt.flag, values[opt.name])
            except ValueError as err:  # the library's argument checks (rfjax._checks) serve here too
                raise UsageError(str(err)) from None
    return values


def _read_toml(path: str) -> dict[str, Any]:
    try:
        with Path(path).open("rb") as handle:
            return tomllib.load(handle)
    except OSError as err:
        raise UsageError(f"--config: cannot read {path} ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise UsageError(f"--config: {path} is not valid TOML ({err})") from None


def _show(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


# ---- checks --------------------------------------------------------------------------


def positive_float(flag: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise UsageError(f"{flag}: must be a finite number > 0, got {value!r}")
    return float(value)


def finite_float(flag: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UsageError(f"{flag}: must be a finite number, got {value!r}")
    return float(value)


def nonnegative_int(flag: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise UsageError(f"{flag}: must be an integer >= 0, got {value!r}")
    return value


def gamma_list(flag: str, value) -> list[float]:
    """A list of discount factors, each finite and > 0 (given as a list or parsed text)."""
    if isinstance(value, str):
        try:
            value = parse_gammas(value)
        except ValueError as err:
            raise UsageError(f"{flag}: cannot read {value!r} ({err})") from None
    if not isinstance(value, (list, tuple)) or not value:
        raise UsageError(f"{flag}: must be a non-empty list of discount factors, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item) or item <= 0:
            raise UsageError(f"{flag}: every discount factor must be a finite number > 0, got {item!r}")
        out.append(float(item))
    return out


def parse_gammas(text: str) -> list[float]:
    """``"0.1,0.5,1"`` or a log-spaced range ``"logspace:START:STOP:COUNT"``."""
    text = text.strip()
    if text.startswith("logspace:"):
        parts = text.split(":")[1:]
        if len(parts) != 3:
            raise ValueError("a log-spaced range is logspace:START:STOP:COUNT, e.g. logspace:0.01:10:8")
        start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        if start <= 0 or stop <= 0 or count < 1:
            raise ValueError("logspace needs START > 0, STOP > 0 and COUNT >= 1")
        return list(log_spaced(start, stop, count))
    return [float(part) for part in text.split(",") if part.strip()]
