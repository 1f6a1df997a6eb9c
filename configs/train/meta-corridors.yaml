# Fine-tune of the shipped D-PPO policy (models/policy/dppo.pt, 348,160 steps on meta.yaml) on
# meta arenas that also have corridors: each row or column of the room grid is, with chance 0.4,
# a 2.5-3.5 m corridor with solid side walls and narrow doors, so corridors meet at L-corners
# like the hallway's. Why: the held-out hallway runs that fail all end in an outer corner of a
# 2.8 m corridor (docs/results.md), a shape that rooms of 5-9 m never show. The hallway itself
# stays held out. Fresh optimiser, so a low constant learning rate (the student fine-tune at
# 2.5e-4 drifted towards a uniform policy). Everything else is meta.yaml.
#   python -m gcs train --config configs/train/meta-corridors.yaml --out runs/dppo-meta-corridors
env_id: "sim:MavNav-v0"
env_kwargs:
  arena: meta
  mode: step
  max_steps: 1000
  randomisation: train
  meta:
    corridor_p: 0.4
obs: depth
init: models/policy/dppo.pt
total_steps: 400000
workers: 2
seed: 2
n_steps: 256
batch_size: 256
n_epochs: 4
learning_rate: 0.0001
lr_schedule: constant
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.2
ent_coef: 0.01
vf_coef: 0.5
max_grad_norm: 0.5
target_kl: 0.03
reward_scale: 0.01
bf16: true
channels_last: true
uint8_buffer: true
torch_threads: 1
checkpoint_every: 20480
keep_checkpoints: 0
train_layers: all
exp_name: dppo-meta-corridors
