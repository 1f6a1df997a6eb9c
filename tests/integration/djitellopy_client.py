"""Run by test_djitellopy.py with a Python that has djitellopy (it needs opencv-python, which must not
share our environment): a standard Tello client flying the emulator. Argument: the emulator's port."""

from __future__ import annotations

import sys
import time

from djitellopy import Tello


def say(*parts: object) -> None:
    # A standalone program whose stdout the test reads (not library code): plain writes.
    sys.stdout.write(" ".join(str(p) for p in parts) + "\n")


def main() -> int:
    t = Tello(host="127.0.0.1")
    # djitellopy binds local 8889/8890 process-wide and sends to port 8889 of the host: point it at
    # the emulator's own port instead (documented in facts-tello.md).
    t.address = ("127.0.0.1", int(sys.argv[1]))
    t.connect()
    say("battery", t.get_battery(), "temp", t.get_temperature(), "height", t.get_height())
    t.streamon()
    fr = t.get_frame_read()
    t0 = time.time()
    while (fr.frame is None or fr.frame.max() == 0) and time.time() - t0 < 15:
        time.sleep(0.1)
    say("frame", None if fr.frame is None else fr.frame.shape)
    t.takeoff()
    say("h after takeoff", t.get_height())
    t.move_forward(50)
    t.rotate_clockwise(90)
    say("yaw", t.get_yaw())
    t.land()
    t.streamoff()
    fr.stop()
    t.end()
    say("DJITELLOPY OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
