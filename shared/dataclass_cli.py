"""A configuration dataclass is the command line: one flag per field, its help and default from the class.

Each field ``some_name: T = default`` becomes ``--some-name``; its help is the ``#:`` comment
lines just above the field in the class source, followed by the real default, so ``--help``
cannot disagree with the code. Types understood: ``int``, ``float``, ``str``, ``bool``
(``--flag``/``--no-flag``), ``X | None`` of those, ``tuple[int, int]`` (``WxH``) and ``dict``
(JSON). Flags left unset keep the dataclass's (or a config file's) value::

    add_dataclass_args(parser, DaggerConfig)
    cfg = dataclass_from_args(DaggerConfig, args, base=DaggerConfig.from_dict(file_data))
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import re
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")

_FIELD = re.compile(r"^\s*(\w+)\s*:")


def field_docs(cls: type) -> dict[str, str]:
    """``{field: its #: comment}`` from the class source (empty where the source is unavailable)."""
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    pending: list[str] = []
    for line in lines:
        s = line.strip()
        if s.startswith("#:"):
            pending.append(s[2:].strip())
            continue
        m = _FIELD.match(line)
        if m and pending:
            docs[m.group(1)] = " ".join(pending)
        if not s.startswith("#"):
            pending = []
    return docs


def parse_wxh(text: str) -> tuple[int, int]:
    """``"320x240"`` -> (320, 240); raises ValueError naming the text otherwise."""
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) < 1 or int(h) < 1:
        raise ValueError(f"expected a size WxH such as 320x240, got {text!r}")
    return int(w), int(h)


def wxh_arg(text: str, lo: int = 1, hi: int = 1 << 16) -> tuple[int, int]:
    """An argparse ``type=`` for WxH (``functools.partial`` it for other bounds): each side in
    ``lo..hi``, or argparse's own one-line error."""
    try:
        w, h = parse_wxh(text)
    except ValueError as e:  # argparse prints an ArgumentTypeError's own words
        raise argparse.ArgumentTypeError(str(e)) from None
    if not (lo <= w <= hi and lo <= h <= hi):
        raise argparse.ArgumentTypeError(f"size {w}x{h} outside {lo}..{hi}")
    return w, h


def _wxh_arg(text: str) -> tuple[int, int]:
    try:
        return parse_wxh(text)
    except ValueError as e:  # argparse prints an ArgumentTypeError's own words
        raise argparse.ArgumentTypeError(str(e)) from None


def _json_dict(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"not JSON ({e}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def _converter(tp: Any) -> tuple[Any, str]:
    """(argparse type, metavar) for a field type; bool is handled by the caller."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _converter(args[0])
    if tp is int:
        return int, "N"
    if tp is float:
        return float, "X"
    if tp is str:
        return str, "TEXT"
    if origin is tuple:
        return _wxh_arg, "WxH"
    if tp is dict or origin is dict:
        return _json_dict, "JSON"
    raise TypeError(f"no command-line form for a field of type {tp!r}")


def _shown(value: Any) -> str:
    if isinstance(value, tuple) and len(value) == 2:
        return f"{value[0]}x{value[1]}"
    if isinstance(value, dict):
        return json.dumps(value)
    return str(value)


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """One flag per field of ``cls`` (module docstring); unset flags parse as None."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    inst = cls()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(inst, f.name)
        text = f"{docs.get(f.name, f.name)} (default: {_shown(default)})".replace("%", "%%")
        tp = hints[f.name]
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
            continue
        conv, metavar = _converter(tp)
        parser.add_argument(flag, type=conv, default=None, metavar=metavar, help=text, dest=f.name)


def dataclass_from_args(cls: type[T], args: argparse.Namespace, base: T | None = None) -> T:
    """``base`` (or the defaults) with every flag that was given replacing its field."""
    start = base if base is not None else cls()
    changes = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if getattr(args, f.name, None) is not None
    }
    return dataclasses.replace(start, **changes)  # type: ignore[type-var]
