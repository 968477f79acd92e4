# The `kitti` weights: the `synthetic` weights (shipped as `general` until the mixture recipe's pair took
# that name) adapted to real KITTI driving frames (no labels), as
# `coteach adapt ../shared/data/unlabelled --sequences 'kitti_*' --weights synthetic` does: two co-teaching
# peers from the shipped network (peer 1 a perturbed copy: the source holds one network), the paper's full objective
# (FMM, CMM, the partner's occlusion maps filtered by R(T), self-supervision in the last quarter),
# random 256x512 crops at the frames' native scale, batch 2, lr 1e-4, the last 10 % of every sequence
# held back (never trained on; adapt's no-ground-truth report reads them). 280 steps.
#   coteach launch --config configs/kitti_adapt.yaml --run-dir runs/kitti_adapt
task: flow
seed: 0
batch_size: 2
schedule: {epochs: 8, epoch_size: 35, tau: 0.8, tk_fraction: 0.1, lambda2_max: 0.15,
  lambda2_start: 0.74, lambda2_ramp: 0.1, lr: 0.0001, lr_decay: 0.95}
runtime:
  kind: distributed
  peers: 2
  topology: pair
  threads: 1
  device: cpu
  pin_cores: true
  checkpoint_every: 20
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
init_from: synthetic
model:
  fmm: true
  cmm: true
  channels: [16, 32, 64, 96, 128, 192]
  corr_radius: 4
  self_corr_radius: 3
  decoder_channels: [128, 128, 96, 64, 32]
  context: true
  normalize_features: true
  center_channels: true
  fmm_self_features: normalized
  output_level: 2
loss:
  photometric: census
  coarse_photometric: l1_ssim
  scale: 0.5
  level_weights: [1.0, 1.0, 1.0, 1.0, 0.0]
  smooth_weight: 2.0
  edge_alpha: 50.0
  occlusion: range
  ss_mask: ddflow
  supervised_weight: 0.0
  census_patch: 7
  fit_coarse_census: true
data:
  kind: frames
  root: ../shared/data/unlabelled
  sequences: [kitti_*]
  crop: [256, 512]
  hold_back: 0.1
augment:
  enabled: true
  flip: true
  vflip: false
  zoom_range: [1.0, 1.5]
  squeeze_range: [0.86, 1.16]
  max_rotation_deg: 17.0
  translation: 0.2
  keep_inside: true
  rel_zoom_range: [0.9, 1.1]
  rel_rotation_deg: 3.0
  rel_translation: 0.015
  brightness_range: [0.8, 1.2]
  contrast_range: [0.8, 1.2]
  saturation_range: [0.8, 1.2]
  gamma_range: [0.8, 1.25]
  blur_prob: 0.2
  blur_sigma_max: 1.0
  noise_prob: 0.5
  noise_std_max: 0.03
  patch_count_max: 3
  patch_size_range: [0.05, 0.2]
optim: {beta1: 0.9, beta2: 0.999, weight_decay: 0.0, grad_clip: 0.0, modulation_lr_scale: 0.1}
