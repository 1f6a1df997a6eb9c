# D-PPO on the meta arenas (new random layout every episode), depth view, the paper's reward and
# network. The reproduction's main run:
#   python -m gcs train --config configs/train/meta.yaml --out runs/dppo-meta
#   python -m gcs train --config configs/train/meta.yaml --out runs/dppo-meta --resume
# Fields and units: gcs/train/config.py (TrainConfig). Flags override this file.
env_id: "sim:MavNav-v0"
env_kwargs:
  arena: meta
  mode: step
  max_steps: 1000          # steps per episode before truncation (400 m at 0.4 m per step)
  randomisation: train     # camera pitch/jitter, angle noise, depth noise, estimator error, looks
obs: depth
total_steps: 2000000
workers: 2
seed: 0
n_steps: 256               # per worker: a rollout is 512 steps with 2 workers
batch_size: 256
n_epochs: 4
learning_rate: 0.0003
lr_schedule: linear
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.2
ent_coef: 0.01
vf_coef: 0.5
max_grad_norm: 0.5
target_kl: 0.03
reward_scale: 0.01         # PPO sees R/100; raw R is logged
bf16: true
channels_last: true
uint8_buffer: true
torch_threads: 1
checkpoint_every: 20480    # about 5 minutes at 70 steps/s
train_layers: all
exp_name: dppo-meta
