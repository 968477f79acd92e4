task: stereo
seed: 1
batch_size: 4
schedule:
  epochs: 3
  epoch_size: 100
  tau: 0.8
  tk_fraction: 0.1
  lambda2_max: 0.0
  lambda2_start: 0.4
  lambda2_ramp: 0.2
  lr: 0.0002
  lr_decay: 0.9
runtime:
  kind: distributed
  peers: 2
  topology: pair
  threads: 1
  device: cpu
  pin_cores: true
  checkpoint_every: 50
  max_restarts: 2
  transport: ipc
  bind: null
  telemetry_bind: null
  heartbeat_ivl_s: 1.0
  heartbeat_timeout_s: 20.0
  step_deadline_factor: 10.0
  step_deadline_floor_s: 30.0
  join_timeout_s: 120.0
  checkpoint_timeout_s: 60.0
  max_bad_messages: 100
  curve: false
  keys_dir: null
  faults: []
init_from: runs/stereo_kitti2/stage1-small
model:
  fmm: true
  cmm: true
  channels:
  - 16
  - 32
  - 64
  - 96
  - 128
  - 192
  corr_radius: 4
  self_corr_radius: 3
  decoder_channels:
  - 128
  - 128
  - 96
  - 64
  - 32
  context: true
  normalize_features: true
  center_channels: true
  output_level: 2
loss:
  photometric: census
  coarse_photometric: l1_ssim
  scale: 0.5
  level_weights:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 0.0
  smooth_weight: 2.0
  edge_alpha: 50.0
  census_patch: 7
  fit_coarse_census: true
  occlusion: lr
  lr_alpha1: 0.05
  lr_alpha2: 1.0
  ss_zoom_max: 1.5
data:
  kind: synthetic
  samples: 100000
  synthetic:
    height: 192
    width: 384
    layers: 3
    background_disparity: 0.5
    ground_slope: 0.3
    tilt: 0.02
    background_max: 20.0
    slope_min: 0.0
    max_disparity: 100.0
    min_gap: 2.0
    texture: images
    texture_root: ../shared/data/frames
    grey_fraction: 0.5
    gain_jitter: 0.1
    seed: 2
  root: null
  frame: 10
  frames: null
  split: training
  resize: null
  crop: null
  skip_bad: false
optim:
  beta1: 0.9
  beta2: 0.999
  weight_decay: 0.0
  grad_clip: 0.0
  modulation_lr_scale: 0.1
