"""Every command line refuses an abbreviated option: argparse would take ``--cap 50`` as the only
option it prefixes (``--cap-m``), so a typo could silently set another setting, and a later
option sharing the prefix would change what an old command means."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from edge.__main__ import build_parser as edge_parser
from gcs.__main__ import build_parser as gcs_parser
from shared import acl
from sim.__main__ import build_parser as sim_parser
from sim.__main__ import build_tello_parser, build_worker_parser


def _parsers(p: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    out = [p]
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                out.extend(_parsers(sp))
    return out


@pytest.mark.parametrize(
    "build",
    [gcs_parser, edge_parser, sim_parser, build_tello_parser, build_worker_parser],
    ids=lambda b: b.__module__ + "." + b.__name__,
)
def test_no_parser_takes_an_abbreviation(build: object) -> None:
    parsers = _parsers(build())  # type: ignore[operator]
    assert parsers and all(p.allow_abbrev is False for p in parsers), [
        p.prog for p in parsers if p.allow_abbrev
    ]


def test_an_abbreviated_option_is_refused_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        gcs_parser().parse_args(["eval", "--cap", "50"])
    assert e.value.code == 2 and "unrecognized arguments: --cap 50" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        acl.main(["--wri"])
    assert e.value.code == 2


def test_the_program_exits_2_on_an_abbreviation() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "edge", "--pilot-land", "3"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "unrecognized arguments: --pilot-land" in r.stderr, r.stderr
