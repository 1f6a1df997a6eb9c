# A one-minute check that training runs end to end on this machine:
#   python -m gcs train --config configs/train/smoke.yaml --out /tmp/smoke
env_kwargs:
  arena: meta
  mode: step
  max_steps: 200
total_steps: 2048
workers: 2
n_steps: 128
batch_size: 256
n_epochs: 2
checkpoint_every: 1024
exp_name: smoke
