"""The D-PPO trainer: stable-baselines3 PPO on the paper's network, over a simulator worker pool.

Modules: :mod:`config` (the arguments dataclass), :mod:`envs` (local workers), :mod:`remote`
(remote ``python -m sim worker`` processes over Zenoh), :mod:`wrappers` (reward scaling and
episode statistics), :mod:`policy` (the fast CPU policy and layer freezing), :mod:`checkpoint`,
:mod:`tblog` (TensorBoard names, progress bar) and :mod:`trainer` (the loop that ties them).
Heavy imports (torch, SB3) live in the modules, never in this package's ``__init__``.
"""
