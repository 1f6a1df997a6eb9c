"""The pybullet simulator: arenas, a Tello-like vehicle and camera, a Gymnasium env, Zenoh node.

Importing ``sim`` registers the Gymnasium id ``MavNav-v0`` (so ``gymnasium.make("sim:MavNav-v0",
arena="meta")`` works from any package); pybullet is imported only when an env is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from shared.sim_env import ENV_NAME as ENV_ID  # the one declaration of the id

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="sim.env:MavNavEnv")
