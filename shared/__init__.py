"""Contracts shared by the three mavnav programs (edge, gcs, sim).

Light on purpose: numpy, OpenCV, msgspec and zenoh only; never torch or pybullet, so the edge
process that runs near the drone stays small.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
