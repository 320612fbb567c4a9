# Sized for 2 CPU cores: resnet18-FPN at 320 x 240, trained from scratch (GroupNorm).
seed: 0
epochs: 5
device: cpu
amp: false
cpu_threads: 0           # 0 = torch's default; 1 is faster when other jobs share the cores
model:
  arch: resnet18_fpn_lite
  min_size: 240
  max_size: 320
  pretrained: none
  norm: gn
  anchor_sizes: [16, 32, 64, 128, 256]
  rpn_batch_size_per_image: 128
  box_batch_size_per_image: 128
data:
  task: functions
  channels: depth3
  batch_size: 2
  workers: 1
  max_val_images: 40
  aug: {hflip: 0.5, vflip: 0.5, rot90: 0.5, depth_noise_m: 0.0005, dropout: 0.002, scale_jitter: 0.0}
optim:
  name: adamw
  lr: 0.001
  weight_decay: 0.0001
  warmup_steps: 50
  schedule: cosine
  clip_grad_norm: 10.0
