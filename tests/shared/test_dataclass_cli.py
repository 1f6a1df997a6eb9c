"""A configuration dataclass is the CLI: flags, help text and defaults come from the class itself."""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from shared.dataclass_cli import (
    add_dataclass_args,
    checked_fields,
    coerce_value,
    dataclass_from_args,
    field_docs,
    parse_set,
    parse_wxh,
)


@dataclass
class Demo:
    """A config."""

    #: How many, in units.
    count: int = 3
    #: A ratio
    #: over two lines.
    ratio: float = 0.5
    name: str = "x"
    #: Optional path.
    path: str | None = None
    #: On or off.
    flag: bool = False
    #: Frame size.
    size: tuple[int, int] = (320, 240)
    #: Extra settings.
    extra: dict[str, int] = field(default_factory=lambda: {"a": 1})


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="demo")
    add_dataclass_args(p, Demo)
    return p


def test_field_docs_come_from_the_comments() -> None:
    docs = field_docs(Demo)
    assert docs["count"] == "How many, in units."
    assert docs["ratio"] == "A ratio over two lines."
    assert "name" not in docs


def test_unset_flags_keep_the_defaults_and_set_ones_replace_them() -> None:
    p = _parser()
    assert dataclass_from_args(Demo, p.parse_args([])) == Demo()
    cfg = dataclass_from_args(
        Demo,
        p.parse_args(["--count", "7", "--flag", "--size", "160x120", "--extra", '{"b": 2}', "--path", "p"]),
    )
    assert (cfg.count, cfg.flag, cfg.size, cfg.extra, cfg.path) == (7, True, (160, 120), {"b": 2}, "p")
    base = Demo(count=9, flag=True)
    cfg = dataclass_from_args(Demo, p.parse_args(["--no-flag"]), base)
    assert (cfg.count, cfg.flag) == (9, False)


def test_help_states_each_default_as_the_code_has_it() -> None:
    text = re.sub(r"\s+", " ", _parser().format_help())
    for frag in (
        "How many, in units. (default: 3)",
        "(default: 0.5)",
        "Optional path. (default: None)",
        "Frame size. (default: 320x240)",
        'Extra settings. (default: {"a": 1})',
    ):
        assert frag in text


@pytest.mark.parametrize("bad", ["320", "320by240", "x240", "0x10", "-3x4"])
def test_wxh_refuses_what_is_not_a_size(bad: str) -> None:
    with pytest.raises(ValueError, match="WxH"):
        parse_wxh(bad)


def test_bad_flag_values_are_argparse_errors(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["--size", "big"])
    assert e.value.code == 2
    assert "expected a size WxH" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parser().parse_args(["--extra", "[1]"])
    assert "expected a JSON object" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "value"),
    [("true", True), ("YES", True), ("1", True), ("false", False), ("no", False), ("0", False)],
)
def test_set_bool_takes_the_usual_spellings(text: str, value: bool) -> None:
    assert parse_set(Demo, f"flag={text}") == ("flag", value)


@pytest.mark.parametrize(
    ("item", "words"),
    [
        ("flag=maybe", "expected a boolean (true/false, 1/0, yes/no), got 'maybe'"),
        ("flag=2", "expected a boolean"),
        ("count=1.5", "expected an integer, got 1.5"),
        ("count=true", "expected an integer, got True"),
        ("ratio=fast", "expected a number, got 'fast'"),
        ("extra=[1]", "expected a JSON object"),
        ("size=big", "expected a size WxH"),
        ("nope=1", "unknown config key 'nope'; known keys: ['count', 'extra', 'flag', 'name', 'path', "),
        ("count", "expected KEY=VALUE"),
    ],
)
def test_set_refuses_a_value_of_the_wrong_type_in_one_line(item: str, words: str) -> None:
    with pytest.raises(ValueError) as e:
        parse_set(Demo, item)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_set_text_fields_take_the_text_as_written() -> None:
    assert parse_set(Demo, "name=007") == ("name", "007")
    assert parse_set(Demo, "path=null") == ("path", None)
    assert parse_set(Demo, "path=runs/a") == ("path", "runs/a")
    assert parse_set(Demo, "ratio=1") == ("ratio", 1.0)
    assert parse_set(Demo, "size=[64, 48]") == ("size", (64, 48))


def test_checked_fields_refuses_unknown_keys_and_bad_types_from_a_file() -> None:
    assert checked_fields(Demo, {"count": 4, "flag": "yes"}) == {"count": 4, "flag": True}
    with pytest.raises(ValueError, match="unknown demo keys"):
        checked_fields(Demo, {"cuont": 4}, "demo")
    with pytest.raises(ValueError, match="path: expected text or null, got 3"):
        checked_fields(Demo, {"path": 3})


def test_coerce_literal_and_optional_numbers() -> None:
    from typing import Literal

    assert coerce_value(Literal["step", "rc"], "rc") == "rc"
    with pytest.raises(ValueError, match="expected one of 'step', 'rc', got 'walk'"):
        coerce_value(Literal["step", "rc"], "walk", "mode")
    assert coerce_value(float | None, None) is None
    with pytest.raises(ValueError, match="target_kl: expected a number or null"):
        coerce_value(float | None, "x", "target_kl")


@dataclass
class Inner:
    #: Address of the thing.
    ip: str = "192.168.10.1"
    #: Local port (0: any).
    local_port: int = field(default=0, metadata={"aliases": ("--inner-old-port",), "metavar": "PORT"})


@dataclass
class Outer:
    inner: Inner = field(default_factory=Inner)
    #: Command mode.
    mode: Literal["step", "rc"] = "step"
    #: Where to write.
    out: Path | None = None
    #: The policy file.
    policy: str = field(default="models/x.pt", metadata={"help_default": "the shipped policy"})


def test_nested_configs_take_a_prefix_literals_choices_and_paths() -> None:
    p = argparse.ArgumentParser(prog="outer")
    add_dataclass_args(p, Outer)
    add_dataclass_args(p, Inner, prefix="inner_")
    text = re.sub(r"\s+", " ", p.format_help())
    assert "--inner-ip TEXT Address of the thing. (default: 192.168.10.1)" in text
    assert "--inner-local-port PORT, --inner-old-port PORT" in text
    assert "--mode {step,rc}" in text and "(default: the shipped policy)" in text
    assert "--inner " not in text  # the nested dataclass itself is no flag

    def build(argv: list[str]) -> Outer:
        a = p.parse_args(argv)
        return dataclass_from_args(Outer, a, Outer(inner=dataclass_from_args(Inner, a, prefix="inner_")))

    assert build([]) == Outer()
    cfg = build(["--inner-ip", "127.0.0.1", "--inner-old-port", "9000", "--mode", "rc", "--out", "d"])
    assert cfg == Outer(inner=Inner("127.0.0.1", 9000), mode="rc", out=Path("d"))
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "fast"])
    assert coerce_value(Path, "a/b") == Path("a/b")
    with pytest.raises(ValueError, match="expected a path"):
        coerce_value(Path, 3)
