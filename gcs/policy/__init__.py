"""The D-PPO policy: the paper's CNN (:mod:`gcs.policy.net`) and policy files with their contract
(:mod:`gcs.policy.files`). Import the submodules directly; this package imports nothing heavy."""
