"""One owner for the Tello link's ports: the SDK's defaults and a local rig's free ones."""

from __future__ import annotations

from shared.tello_link import TELLO_CMD_PORT, TELLO_STATE_PORT, TELLO_VIDEO_PORT, TelloPorts


def test_defaults_are_the_sdk_ports() -> None:
    # facts-tello.md: commands on 8889, state to 8890, video to 11111.
    assert (TELLO_CMD_PORT, TELLO_STATE_PORT, TELLO_VIDEO_PORT) == (8889, 8890, 11111)
    assert TelloPorts() == TelloPorts(8889, 8890, 11111)


def test_free_ports_differ_and_become_the_flags_of_both_ends() -> None:
    p = TelloPorts.free()
    assert len({p.cmd, p.state, p.video}) == 3 and all(1024 <= x <= 65535 for x in (p.cmd, p.state, p.video))
    assert p.flags() == [
        "--tello-cmd-port", str(p.cmd),
        "--tello-state-port", str(p.state),
        "--tello-video-port", str(p.video),
    ]  # fmt: skip
    assert p.flags(cmd=4000)[:2] == ["--tello-cmd-port", "4000"] and p.flags(cmd=4000)[2:] == p.flags()[2:]
