# The demo: CoT-AMFlow co-teaching of 2 networks on the embedded synthetic data.
# A few minutes on a 2-core laptop; the loss falls within the first hundred steps.
#   coteach launch --peers 2 --config configs/demo.yaml
task: flow
seed: 0
batch_size: 4
schedule:
  epochs: 10            # T_max; R(T) reaches 1 - tau after T_k = 1 epoch, lambda2 ramps in epochs 5-6
  epoch_size: 20        # steps per epoch -> 200 steps in all
  tau: 0.8
  lr: 0.0005
  lr_decay: 0.95
runtime:
  kind: distributed     # one process per network, pinned to one core each; `--runtime local` for one process
  peers: 2
  topology: pair
  checkpoint_every: 50
model:
  fmm: true
  cmm: true
  channels: [16, 32, 64, 96]   # 4 pyramid levels (the paper's 6 need larger frames)
loss:
  photometric: census
  scale: 0.5
data:
  kind: synthetic
  samples: 2000
  synthetic:
    height: 64
    width: 96
    layers: 2
    max_translation: 4.0
    background_motion: 3.0
