"""What a program's ``--help`` says of each field of its config dataclass (shared by the CLI tests).

The help is formatted one option a line (a very wide formatter: no wrapping, no hyphen breaks) so
that each flag's line can be checked for the default the dataclass really has.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from collections.abc import Callable
from typing import Any

from shared.dataclass_cli import flag_of


def help_lines(add_arguments: Callable[[argparse.ArgumentParser], None]) -> dict[str, str]:
    """``{--flag: its line of --help}`` for every option ``add_arguments`` adds (aliases included)."""

    def wide(prog: str) -> argparse.HelpFormatter:
        return argparse.HelpFormatter(prog, width=100_000, max_help_position=100_000)

    parser = argparse.ArgumentParser(prog="x", formatter_class=wide)
    add_arguments(parser)
    lines: dict[str, str] = {}
    for line in parser.format_help().splitlines():
        if line.startswith("  -"):
            for flag in re.findall(r"(--[\w-]+)", line.split("  ")[1]):
                lines.setdefault(flag, line)
    return lines


def shown_default(f: dataclasses.Field[Any], value: Any) -> str:
    """How ``--help`` must state field ``f``'s default ``value`` (its help_default, else the value)."""
    if "help_default" in f.metadata:
        return str(f.metadata["help_default"])
    if isinstance(value, tuple) and len(value) == 2:
        return f"{value[0]}x{value[1]}"
    if isinstance(value, dict):
        return json.dumps(value)
    return str(value)


def assert_help_states_defaults(
    add_arguments: Callable[[argparse.ArgumentParser], None],
    cls: type,
    prefix: str = "",
    skip: tuple[str, ...] = (),
) -> int:
    """Each field of ``cls`` (but ``skip`` and nested configs) has its flag, stating the class's
    default; returns how many fields were checked."""
    lines = help_lines(add_arguments)
    inst = cls()
    checked = 0
    for f in dataclasses.fields(cls):
        value = getattr(inst, f.name)
        if f.name in skip or dataclasses.is_dataclass(value):
            continue
        flag = flag_of(f.name, prefix)
        assert flag in lines, f"{cls.__name__}.{f.name}: no {flag} in --help"
        want = f"default: {shown_default(f, value)})"
        assert want in lines[flag], f"{flag}: --help says {lines[flag]!r}, the class {want!r}"
        for alias in f.metadata.get("aliases", ()):
            assert lines.get(alias) == lines[flag], f"{alias} is not an alias of {flag}"
        checked += 1
    return checked
