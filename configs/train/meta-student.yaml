# Fine-tune of the shipped D-PPO policy (models/policy/dppo.pt, 245,760 steps on meta.yaml) on
# the meta arenas with the student depth network's fitted error (models/student/error_model.json:
# blur, gamma distortion, correlated residual noise) in place of the train preset's milder
# estimator error, so that the policy sees what the pilot's real input looks like (the
# reproduction's student-in-the-loop goal). Everything else is meta.yaml.
# Tried on 2026-12-13 and stopped at 92k steps: it made things worse. The student-in-the-loop
# hallway MSF of the step-61,440 checkpoint fell to 28 m (the policy it started from: 186 m, same
# seeds and cap), and the policy's entropy rose towards uniform (ln 49) near 78k steps. See
# docs/results.md ("What was tried").
#   python -m gcs train --config configs/train/meta-student.yaml --out runs/dppo-meta-student
env_id: "sim:MavNav-v0"
env_kwargs:
  arena: meta
  mode: step
  max_steps: 1000
  randomisation:
    base: train
    estimator: models/student/error_model.json
obs: depth
init: models/policy/dppo.pt
total_steps: 270000
workers: 2
seed: 1
n_steps: 256
batch_size: 256
n_epochs: 4
learning_rate: 0.00025     # where meta.yaml's linear schedule stood at 245,760 steps
lr_schedule: linear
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
train_layers: all
exp_name: dppo-meta-student
