model:
  stage: 1
  num_planes: 64
  mindepth: 0.5
  feature_channels: 16
  feature_base: 8
  feature_blocks:
  - 1
  - 1
  - 1
  - 1
  volume_channels: 8
  context_widths:
  - 16
  - 16
  - 16
  - 16
  - 16
  - 16
  nnet_channels: 8
  nnet_widths:
  - 16
  - 16
  - 16
  - 16
  - 16
  - 16
  nnet_dilations:
  - 1
  - 2
  - 4
  - 6
  - 8
  - 1
  - 1
  cost_mode: concat
  groups: 8
  with_nnet: true
  consistency_base: 32
  consistency_levels: 4
data:
  dataset: synthetic
  path: runs/nn2
  split: train
  val_split: test
  num_sources: 2
  crop: null
  scale_range:
  - 1.0
  - 1.25
  jitter: true
  require_normals: false
  batch_size: 4
  workers: 1
optim:
  lr: 0.0002
  betas:
  - 0.9
  - 0.999
  weight_decay: 0.0
  schedule: cosine
  warmup_steps: 20
  step_size: 10000
  grad_clip: null
loss:
  lambda_z: 0.7
  lambda_n: 3.0
  lambda_c: 0.1
out_dir: runs/ft64
steps: 440
seed: 0
device: cpu
amp: none
ops: fused
efficient: null
checkpoint_activations: null
channels_last: null
cudnn_benchmark: null
accumulate: 1
sync_bn: false
init_from: models/nassd_synthetic_bf16.pt
train_part: all
log_every: 10
ckpt_every: 50
keep_last: 2
val_every: 100000
val_samples: 50
skip_nonfinite: false
time_budget: 6000.0
