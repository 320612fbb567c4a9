# Whole-part (object recognition) model for the estimator's object term (w3) and the
# "without function" baseline, sized for 2 CPU cores. A rod spans ~150-250 px of a
# 640 x 480 frame, so whole parts need no full resolution: the frame is halved to
# 320 x 240 (train and evaluation alike) and seen whole, with no crop window (a window
# would cut most rods in two). Masks are pasted back at the frame's size.
# `make train` trains it after the function model (configs/train/cpu_small.yaml).
seed: 0
epochs: 4
device: cpu
amp: false
cpu_threads: 0
model:
  arch: resnet18_fpn_lite
  min_size: 240
  max_size: 320
  resize_train: true
  pretrained: none
  norm: gn
  anchor_sizes: [16, 32, 64, 128, 256]
  mask_threshold: 0.5
  rpn_batch_size_per_image: 128
  box_batch_size_per_image: 128
  box_detections_per_img: 50    # a pile has at most 15 parts
data:
  task: objects
  channels: depth3
  batch_size: 2
  workers: 1
  max_val_images: 32
  aug: {hflip: 0.5, vflip: 0.5, rot90: 0.5, depth_noise_m: 0.0005, dropout: 0.002, scale_jitter: 0.0}
optim:
  name: adamw
  lr: 0.001
  weight_decay: 0.0001
  warmup_steps: 50
  schedule: cosine
  clip_grad_norm: 10.0
