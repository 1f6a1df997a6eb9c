"""A configuration dataclass is the CLI: flags, help text and defaults come from the class itself."""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, field

import pytest

from shared.dataclass_cli import add_dataclass_args, dataclass_from_args, field_docs, parse_wxh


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
