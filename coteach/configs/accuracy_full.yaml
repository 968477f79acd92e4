# The accuracy study on the paper's network (benchmarks/accuracy.py --config configs/accuracy_full.yaml):
# stage 1 of configs/full_model.yaml as one plain config. The full AMFlow (6 levels 16..192, context
# network, FMM + CMM, per-channel feature centring), 2 networks, 128x128 synthetic pairs with two layers
# and background motion to 32 px, a constant lr of 4e-4. Every variant is this file plus --set overrides
# (topology, model.fmm/cmm, seed) and the step budget (schedule.epoch_size x schedule.epochs);
# BENCHMARKS.md lists the exact command per row. No self-supervision term (lambda2 = 0): at this budget
# the teacher it would copy is itself only a few hundred steps old, and its student pass doubles a step.
task: flow
seed: 1
batch_size: 4
schedule:
  epochs: 3             # R(T) = 1 in the first epoch, then 1 - tau = 0.2 (T is counted in epochs)
  epoch_size: 100       # benchmarks/accuracy.py sets it from --steps
  tau: 0.8
  lr: 0.0004
  lr_decay: 1.0
  lambda2_max: 0.0
runtime:
  kind: distributed
  peers: 2
  topology: pair
  checkpoint_every: 100
model:
  fmm: true
  cmm: true
  context: true
optim:
  modulation_lr_scale: 0.1
loss:
  photometric: census
  coarse_photometric: l1_ssim
  scale: 0.5
data:
  kind: synthetic
  samples: 100000
  synthetic: {height: 128, width: 128, layers: 2, max_translation: 12.0, background_motion: 32.0}
