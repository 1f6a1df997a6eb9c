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
from pathlib import Path
from typing import Any, Protocol, TypeVar

T = TypeVar("T")

_FIELD = re.compile(r"^\s*(\w+)\s*:")
_MARKUP = re.compile(r"``([^`]+)``|:\w+:`~?([^`]+)`")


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


_TRUE = ("true", "1", "yes")
_FALSE = ("false", "0", "no")
_NONE = type(None)


def coerce_value(tp: Any, value: Any, name: str = "value") -> Any:
    """``value`` (JSON- or YAML-decoded, or raw text) as a field of type ``tp``, else a ValueError.

    The error is one line naming the field, what it takes and what it got. ``bool`` takes
    true/false, 1/0 or yes/no (any case) and JSON true/false; ``int`` an integer (not a bool);
    ``float`` a number; ``str`` text; ``Literal`` one of its values; ``X | None`` also null;
    ``dict``/``list``/``tuple`` a JSON object/array; ``Any`` anything.
    """
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and _NONE in args:
            return None
        errors: list[str] = []
        for a in args:
            if a is _NONE:
                continue
            try:
                return coerce_value(a, value, name)
            except ValueError as e:
                errors.append(str(e).split(": expected ", 1)[-1].split(", got ")[0])
        none = " or null" if _NONE in args else ""
        raise ValueError(f"{name}: expected {' or '.join(errors)}{none}, got {value!r}")
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value in choices:
            return value
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueError(f"{name}: expected a boolean (true/false, 1/0, yes/no), got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str) and re.fullmatch(r"\s*[-+]?\d+\s*", value):
            return int(value)
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ValueError(f"{name}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ValueError(f"{name}: expected text, got {value!r}")
    if tp is Path:
        if isinstance(value, str | Path) and str(value):
            return Path(value)
        raise ValueError(f"{name}: expected a path, got {value!r}")
    if tp is dict or origin is dict:
        if isinstance(value, dict):
            return value
        raise ValueError(f"{name}: expected a JSON object, got {value!r}")
    if tp is list or origin is list:
        if isinstance(value, list):
            return value
        raise ValueError(f"{name}: expected a JSON array, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            try:
                return parse_wxh(value)
            except ValueError:
                raise ValueError(f"{name}: expected a size WxH such as 320x240, got {value!r}") from None
        if isinstance(value, list | tuple):
            items = [a for a in typing.get_args(tp) if a is not Ellipsis]
            if len(typing.get_args(tp)) == 2 and typing.get_args(tp)[1] is Ellipsis:
                return tuple(coerce_value(items[0], v, name) for v in value)
            if len(value) == len(items):
                return tuple(coerce_value(a, v, name) for a, v in zip(items, value, strict=True))
        raise ValueError(f"{name}: expected an array of {len(typing.get_args(tp))} values, got {value!r}")
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ValueError(f"{name}: expected {getattr(tp, '__name__', tp)}, got {value!r}")


def checked_fields(cls: type, data: dict[str, Any], what: str = "config") -> dict[str, Any]:
    """``data`` with every value coerced to its field's type; unknown keys and bad values refused.

    One ValueError naming the key (and the known keys, or what the field takes), so a config file
    or ``--set key=value`` with ``bf16: maybe`` fails before any work instead of running anyway.
    """
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        # A silently ignored key is how PEDRA's transfer learning never took effect.
        raise ValueError(f"unknown {what} keys {unknown}; known keys: {sorted(names)}")
    return {k: coerce_value(hints[k], v, k) for k, v in data.items()}


def parse_set(cls: type, item: str, what: str = "config") -> tuple[str, Any]:
    """``"key=value"`` (``--set``) -> (key, the value as the field's type), or one ValueError.

    The value is JSON where it parses as JSON, else the text itself (so ``exp_name=run1`` and
    ``bf16=false`` both work); a text field always takes the text as written (``exp_name=007``).
    """
    key, eq, text = item.partition("=")
    key = key.strip()
    if not key or not eq:
        raise ValueError(f"--set {item!r}: expected KEY=VALUE")
    hints = typing.get_type_hints(cls)
    if key not in {f.name for f in dataclasses.fields(cls)}:
        known = sorted(f.name for f in dataclasses.fields(cls))
        raise ValueError(f"--set {item!r}: unknown {what} key {key!r}; known keys: {known}")
    value: Any
    try:
        value = json.loads(text)
    except ValueError:
        value = text
    tp = hints[key]
    takes_text = tp is str or (
        typing.get_origin(tp) in (typing.Union, types.UnionType) and str in typing.get_args(tp)
    )
    if takes_text and not isinstance(value, str) and not (value is None and text.strip() == "null"):
        value = text
    try:
        return key, coerce_value(tp, value, key)
    except ValueError as e:
        raise ValueError(f"--set {item!r}: {str(e).split(': ', 1)[1]}") from None


def _converter(tp: Any) -> tuple[Any, str, tuple[Any, ...] | None]:
    """(argparse type, metavar, choices) for a field type; bool is handled by the caller."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _converter(args[0])
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        kinds = {type(c) for c in choices}
        if len(kinds) != 1 or next(iter(kinds)) not in (str, int):
            raise TypeError(f"no command-line form for {tp!r}: Literal of one type, str or int")
        return next(iter(kinds)), "{" + ",".join(map(str, choices)) + "}", choices
    if tp is int:
        return int, "N", None
    if tp is float:
        return float, "X", None
    if tp is str:
        return str, "TEXT", None
    if tp is Path:
        return Path, "PATH", None
    if origin is tuple:
        return _wxh_arg, "WxH", None
    if tp is dict or origin is dict:
        return _json_dict, "JSON", None
    raise TypeError(f"no command-line form for a field of type {tp!r}")


def _shown(value: Any) -> str:
    if isinstance(value, tuple) and len(value) == 2:
        return f"{value[0]}x{value[1]}"
    if isinstance(value, dict):
        return json.dumps(value)
    return str(value)


class ArgumentAdder(Protocol):
    """An ``argparse.ArgumentParser`` or one of its argument groups."""

    def add_argument(self, *name_or_flags: str, **kwargs: Any) -> Any: ...


def flag_of(name: str, prefix: str = "") -> str:
    """The command-line flag of field ``name`` under ``prefix`` (``tello_``, ``ip`` -> ``--tello-ip``)."""
    return "--" + (prefix + name).replace("_", "-")


def add_dataclass_args(
    parser: ArgumentAdder,
    cls: type,
    skip: tuple[str, ...] = (),
    prefix: str = "",
    fill_defaults: bool = False,
) -> None:
    """One flag per field of ``cls`` (module docstring); unset flags parse as None, or with
    ``fill_defaults`` as the class's defaults (for a program with no config file under its flags:
    the parsed Namespace then holds what it runs with; ``list`` fields stay None, as argparse
    appends to a default list in place).

    ``prefix`` names a nested config's flags and their ``args`` attributes (``prefix="tello_"``:
    field ``ip`` is ``--tello-ip``, read back with the same prefix). A field's ``metadata`` may
    set ``flag`` (its spelling, where the field name reads badly on a command line),
    ``aliases`` (older spellings that still work), ``metavar``, ``type`` (an argparse ``type=``
    that validates each value), ``choices``, and ``help_default`` (what ``--help`` says for a
    default computed at run time, e.g. "the shipped policy"). A ``list[X]`` field is a repeatable
    flag. Fields that are themselves dataclasses are skipped: add them with their own prefix.
    """
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    inst = cls()
    for f in dataclasses.fields(cls):
        if f.name in skip or dataclasses.is_dataclass(hints[f.name]):
            continue
        meta = f.metadata
        flags = [meta.get("flag", flag_of(f.name, prefix)), *meta.get("aliases", ())]
        default = meta.get("help_default", _shown(getattr(inst, f.name)))
        # Docstring markup (``x``, :class:`X`) reads as noise in a terminal.
        doc = _MARKUP.sub(lambda m: m.group(1) or m.group(2), docs.get(f.name, f.name))
        text = f"{doc} (default: {default})".replace("%", "%%")
        dest = prefix + f.name
        tp = hints[f.name]
        repeat = typing.get_origin(tp) is list
        unset = getattr(inst, f.name) if fill_defaults and not repeat else None
        if tp is bool:
            parser.add_argument(
                *flags, action=argparse.BooleanOptionalAction, default=unset, help=text, dest=dest
            )
            continue
        conv, metavar, choices = _converter(typing.get_args(tp)[0] if repeat else tp)
        parser.add_argument(
            *flags,
            action="append" if repeat else "store",
            type=meta.get("type", conv),
            default=unset,
            # Choices given without a metavar show themselves ({peer,client,router}).
            metavar=meta.get("metavar", None if "choices" in meta else metavar),
            choices=meta.get("choices", choices),
            help=text,
            dest=dest,
        )


def dataclass_from_args(cls: type[T], args: argparse.Namespace, base: T | None = None, prefix: str = "") -> T:
    """``base`` (or the defaults) with every flag that was given replacing its field."""
    start = base if base is not None else cls()
    changes = {
        f.name: getattr(args, prefix + f.name)
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if getattr(args, prefix + f.name, None) is not None
    }
    return dataclasses.replace(start, **changes)  # type: ignore[type-var]
