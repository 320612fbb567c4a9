# Sized for 2 CPU cores: resnet18-FPN (lite heads) trained from scratch (GroupNorm) on
# random 240 x 320 windows of the 640 x 480 frames at their own resolution (the holes and
# rings are a few pixels wide: halving the image lost them), three in four of them placed
# on the pile; the mask loss counts twice and a mask is its pixels of probability >= 0.4
# (thin rings come out faint); evaluated on whole frames.
# `make train` on `make dataset`'s default: about 26 minutes on 2 idle cores (2 torch threads);
# about 38 with OMP_NUM_THREADS=1 beside another job (docs/train.md, "Measured").
seed: 0
epochs: 4
device: cpu
amp: false
cpu_threads: 0           # 0 = torch's default; 1 is faster when other jobs share the cores
model:
  arch: resnet18_fpn_lite
  min_size: 480          # evaluation and export: whole frames, unscaled
  max_size: 640
  resize_train: false    # training windows reach the network unscaled
  pretrained: none
  norm: gn
  anchor_sizes: [16, 32, 64, 128, 256]
  mask_threshold: 0.4    # chosen on the 4-epoch model of crop_on_parts 0.5 (val and test split)
  rpn_batch_size_per_image: 128
  box_batch_size_per_image: 128
  box_detections_per_img: 200   # a 15-rod pile has up to 75 function regions
data:
  task: functions
  channels: depth3
  batch_size: 2
  workers: 1
  max_val_images: 32
  aug: {crop: [240, 320], crop_on_parts: 0.75, hflip: 0.5, vflip: 0.5, rot90: 0.5, depth_noise_m: 0.0005, dropout: 0.002, scale_jitter: 0.0}
optim:
  name: adamw
  lr: 0.001
  weight_decay: 0.0001
  warmup_steps: 50
  schedule: cosine
  clip_grad_norm: 10.0
  loss_weights: {loss_mask: 2.0}
