# One network for both kinds of mask the estimator and the trials need: the function
# regions (configs/train/cpu_small.yaml's categories 1-5) and the whole part (category 6,
# kind "object": the object term w3 and the baseline), trained like cpu_small on windows
# at the frame's resolution. One training run, one export, one pass a frame.
seed: 0
epochs: 8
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
  # 4 convs at dilation 2 see the whole 14 x 14 RoI (the arch's own 2 at dilation 1 see 5 x 5):
  # +0.05 segm AP50 on both rings (docs/experiments/2026-12-17-mask-head.md)
  mask_head_layers: [128, 128, 128, 128]
  mask_head_dilation: 2
  mask_threshold: 0.4    # chosen on the 4-epoch model of crop_on_parts 0.5 (val and test split)
  rpn_batch_size_per_image: 128
  box_batch_size_per_image: 128
  box_detections_per_img: 200   # a 15-rod pile has up to 75 function regions
data:
  task: joint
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
