"""The edge relay between a Tello (UDP, H.264) and Zenoh, with failsafes. Light: no torch, no pybullet."""
