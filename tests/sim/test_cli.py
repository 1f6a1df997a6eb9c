"""The simulator's three programs take their options from config dataclasses: ``python -m sim``
(``NodeConfig``), ``python -m sim --tello`` (``TelloProgramConfig``) and ``python -m sim worker``
(``WorkerConfig``). Their ``--help`` states the dataclass defaults, flags land in the right fields,
old spellings still work, and a bad value is one ``error:`` line with exit 2."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import typing
from typing import Any

import pytest

from shared.dataclass_cli import field_docs, flag_of
from sim import node, tello, worker
from sim.__main__ import build_parser, build_tello_parser, build_worker_parser
from sim.arenas import ARENAS, DENSITIES, ArenaName, Density
from sim.config import TruthDepthConfig, WorldConfig, parse_config
from tests.conftest import REPO

pytestmark = pytest.mark.timeout(60)

#: (program's parser, the config classes whose fields are its flags, (class, prefix, skipped)).
Part = tuple[type, str, tuple[str, ...]]
NODE_PARTS: list[Part] = [(WorldConfig, "", ()), (TruthDepthConfig, "", ()), (node.NodeConfig, "", ())]
TELLO_PARTS: list[Part] = [
    (WorldConfig, "", ()),
    (TruthDepthConfig, "", ()),
    (tello.EmulatorConfig, "tello_", tello.NOT_FLAGS),
    (tello.TelloProgramConfig, "", ()),
]
WORKER_PARTS: list[Part] = [(worker.WorkerConfig, "", ())]
PROGRAMS = {
    "node": (build_parser, NODE_PARTS),
    "tello": (build_tello_parser, TELLO_PARTS),
    "worker": (build_worker_parser, WORKER_PARTS),
}


def _flag_fields(cls: type, skip: tuple[str, ...]) -> list[dataclasses.Field[Any]]:
    hints = typing.get_type_hints(cls)
    return [
        f
        for f in dataclasses.fields(cls)
        if f.name not in skip and not dataclasses.is_dataclass(hints[f.name])
    ]


def _shown(value: Any) -> str:
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return f"{value[0]}x{value[1]}"
    return "{}" if value == {} else str(value)


def _help(parser: argparse.ArgumentParser, monkeypatch: pytest.MonkeyPatch) -> str:
    # A wide terminal: argparse wraps help on hyphens too, which would split "--no-realtime".
    monkeypatch.setenv("COLUMNS", "400")
    return " ".join(parser.format_help().split())


@pytest.mark.parametrize("program", sorted(PROGRAMS))
def test_help_and_parser_defaults_are_the_dataclass_defaults(
    program: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    build, parts = PROGRAMS[program]
    parser = build()
    text = _help(parser, monkeypatch)
    checked = 0
    for cls, prefix, skip in parts:
        docs, inst = field_docs(cls), cls()
        for f in _flag_fields(cls, skip):
            default = getattr(inst, f.name)
            assert parser.get_default(prefix + f.name) == default, (cls.__name__, f.name)
            shown = f.metadata.get("help_default", _shown(default))
            assert flag_of(f.name, prefix) in text, f.name
            assert f"{docs[f.name]} (default: {shown})" in text, (cls.__name__, f.name)
            checked += 1
    assert checked >= {"node": 17, "tello": 14, "worker": 10}[program]
    # Spot checks in plain figures, so a default changed in the class shows up here too.
    plain = {
        "node": ["--camera-size WxH", "(default: 320x240)", "(default: 15.0)", "(default: hallway)"],
        "tello": ["--tello-bind IP", "(default: 0.0.0.0)", "(default: 8889)", "(default: 11111)"],
        "worker": ["(default: sim:MavNav-v0)", "--obs {depth,rgb}", "--env-kwargs JSON"],
    }[program]
    for piece in plain:
        assert piece in text, piece


def test_node_flags_land_in_their_fields() -> None:
    parser = build_parser()
    assert node.NodeConfig.from_args(parser.parse_args([])) == node.NodeConfig()
    argv = [
        "--arena", "testbed", "--density", "low", "--seed", "3", "--start-index", "2",
        "--publish-depth", "--depth-dtype", "float32", "--airborne", "--camera-size", "64x48",
        "--rate", "2", "--state-rate", "5", "--no-realtime", "--jpeg-quality", "70", "--margin", "0.1",
        "--pilot-hover-s", "0", "--pilot-land-s", "1.5", "--operator-hover-s", "2", "--operator-land-s", "3",
        "--vehicle", "v7",
    ]  # fmt: skip
    args = parser.parse_args(argv)
    cfg = node.NodeConfig.from_args(args)
    assert cfg == node.NodeConfig(
        world=WorldConfig(arena="testbed", density="low", seed=3, start_index=2),
        depth=TruthDepthConfig(publish_depth=True, depth_dtype="float32"),
        airborne=True,
        camera_size=(64, 48),
        rate=2.0,
        state_rate=5.0,
        realtime=False,
        jpeg_quality=70,
        margin=0.1,
        pilot_hover_s=0.0,
        pilot_land_s=1.5,
        operator_hover_s=2.0,
        operator_land_s=3.0,
    )
    assert args.vehicle == "v7"  # the Zenoh flags stay shared.transport's


def test_tello_flags_land_in_their_fields_and_old_spellings_work() -> None:
    parser = build_tello_parser()
    assert tello.config_from_args(parser.parse_args(["--tello"])) == tello.TelloProgramConfig()
    argv = [
        "--tello", "--tello-bind", "127.0.0.1", "--tello-cmd-port", "9889", "--tello-state-port", "9890",
        "--tello-video-port", "11112", "--tello-render-size", "160x120", "--tello-fps", "20",
        "--tello-render-fps", "10", "--tello-video-stall", "1:2.5", "--tello-video-stall", "0:streamon",
        "--tello-world", "open", "--publish-truth", "--publish-depth", "--arena", "warehouse", "--seed", "4",
        "--start-index", "1",
    ]  # fmt: skip
    cfg = tello.config_from_args(parser.parse_args(argv))
    assert cfg.emulator == tello.EmulatorConfig(
        cmd_port=9889,
        state_port=9890,
        video_port=11112,
        bind_ip="127.0.0.1",
        render_size=(160, 120),
        fps=20.0,
        render_fps=10.0,
        video_stalls=((1.0, 2.5), (0.0, None)),
    )
    assert cfg.world == WorldConfig(arena="warehouse", seed=4, start_index=1)
    assert (cfg.tello_world, cfg.publish_truth, cfg.depth.publish_depth) == ("open", True, True)
    # The new spelling of the bind address works as well as the old one.
    new = tello.config_from_args(parser.parse_args(["--tello", "--tello-bind-ip", "127.0.0.2"]))
    assert new.emulator.bind_ip == "127.0.0.2"
    # A second parse starts from the class defaults again (no stall appended to the default).
    assert tello.config_from_args(parser.parse_args(["--tello"])).emulator.video_stalls == ()


def test_tello_refuses_every_node_flag_and_the_node_every_tello_flag() -> None:
    """``python -m sim --tello`` accepts only the flags it uses: none of NodeConfig's own."""
    tp, np_ = build_tello_parser(), build_parser()
    hints = typing.get_type_hints(node.NodeConfig)
    for f in _flag_fields(node.NodeConfig, ()):
        flag = flag_of(f.name)
        argv = [flag] if hints[f.name] is bool else [flag, "1"]
        with pytest.raises(SystemExit) as e:
            tp.parse_args(["--tello", *argv])
        assert e.value.code == 2, flag
    for flag in ("--tello-cmd-port", "--tello-fps", "--tello-bind"):
        with pytest.raises(SystemExit):
            np_.parse_args([flag, "1"])


def test_worker_flags_land_in_their_fields() -> None:
    parser = build_worker_parser()
    assert worker.WorkerConfig.from_args(parser.parse_args([])) == worker.WorkerConfig()
    argv = [
        "--pool", "lab", "--index", "3", "--env-id", "x:Y-v0", "--arena", "hallway", "--density", "low",
        "--obs", "rgb", "--mode", "rc", "--max-steps", "25", "--cap-m", "50",
        "--env-kwargs", '{"meta": {"corridor_p": 0.4}, "max_steps": 9}',
    ]  # fmt: skip
    cfg = worker.WorkerConfig.from_args(parser.parse_args(argv))
    assert (cfg.pool, cfg.index, cfg.env_id) == ("lab", 3, "x:Y-v0")
    # A flag wins over the same key in --env-kwargs; unset flags add nothing (the env's defaults).
    assert cfg.make_kwargs() == {
        "meta": {"corridor_p": 0.4}, "max_steps": 25, "arena": "hallway", "density": "low",
        "obs": "rgb", "mode": "rc", "cap_m": 50.0,
    }  # fmt: skip
    assert worker.WorkerConfig(max_steps=40).make_kwargs() == {"max_steps": 40}


def test_arena_and_density_choices_are_the_constants() -> None:
    """The Literal types are the one list: the flags' choices and ARENAS/DENSITIES agree."""
    assert typing.get_args(ArenaName) == ARENAS and typing.get_args(Density) == DENSITIES
    assert typing.get_type_hints(WorldConfig)["arena"] == ArenaName
    parser = build_parser()
    for arena in ARENAS:
        for density in DENSITIES:
            cfg = node.NodeConfig.from_args(parser.parse_args(["--arena", arena, "--density", density]))
            assert (cfg.world.arena, cfg.world.density) == (arena, density)
    assert "{" + ",".join(ARENAS) + "}" in parser.format_help()


BAD = [
    ("node", ["--camera-size", "4x4"], "--camera-size"),
    ("node", ["--jpeg-quality", "0"], "--jpeg-quality"),
    ("node", ["--seed", "-1"], "--seed"),
    ("node", ["--start-index", "-2"], "--start-index"),
    ("node", ["--arena", "moon"], "--arena"),
    ("node", ["--rate", "fast"], "--rate"),
    ("tello", ["--tello", "--tello-render-size", "4096x5000"], "--tello-render-size"),
    ("tello", ["--tello", "--tello-fps", "0"], "--tello-fps"),
    ("tello", ["--tello", "--tello-video-stall", "1"], "--tello-video-stall"),
    ("tello", ["--tello", "--tello-world", "moon"], "--tello-world"),
    ("worker", ["--pool", "a/b"], "pool"),
    ("worker", ["--index", "-1"], "--index"),
    ("worker", ["--env-kwargs", "[1]"], "--env-kwargs"),
    ("worker", ["--obs", "sonar"], "--obs"),
]


@pytest.mark.parametrize(("program", "argv", "named"), BAD)
def test_bad_values_are_one_error_line_and_exit_2(
    program: str, argv: list[str], named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    build = PROGRAMS[program][0]
    make = {
        "node": node.NodeConfig.from_args,
        "tello": tello.config_from_args,
        "worker": worker.WorkerConfig.from_args,
    }[program]
    with pytest.raises(SystemExit) as e:
        parse_config(build(), argv, make)
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if "error:" in ln]
    assert e.value.code == 2 and len(errors) == 1 and named in errors[0], err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "argv",
    [
        ["--camera-size", "4x4"],
        ["--tello", "--tello-render-size", "2x2"],
        ["worker", "--pool", "a/b"],
    ],
)
def test_bad_values_from_the_real_program(argv: list[str]) -> None:
    """The same through ``python -m sim`` itself: the dispatcher turns a config's refusal into exit 2."""
    r = subprocess.run(
        [sys.executable, "-m", "sim", *argv], capture_output=True, text=True, timeout=50, cwd=REPO
    )
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert r.returncode == 2 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
