"""The pybullet simulator: arenas, a Tello-like vehicle and camera, a Gymnasium env, Zenoh node."""
