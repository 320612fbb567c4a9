# The paper's Mask R-CNN training (section 5.1): 30 epochs, batch 16, on a CUDA GPU.
# Fine-tunes torchvision's COCO weights (maskrcnn_resnet50_fpn_v2_coco-73cbd019.pth in
# the torch hub cache, $TORCH_HOME/hub/checkpoints/); set model.pretrained: none to
# train from scratch, or give a local .pth path.
seed: 0
epochs: 30
device: auto
amp: true
model:
  arch: maskrcnn_resnet50_fpn_v2
  min_size: 480          # 640 x 480 depth images at their own size
  max_size: 640
  pretrained: coco
  anchor_sizes: [16, 32, 64, 128, 256]
data:
  task: functions
  channels: depth3
  batch_size: 16         # global: split over torchrun's processes
  workers: 6
  aug: {hflip: 0.5, vflip: 0.5, rot90: 0.5, depth_noise_m: 0.001, dropout: 0.005, scale_jitter: 0.1}
optim:
  name: sgd
  lr: 0.02               # torchvision references/detection for batch 16
  momentum: 0.9
  weight_decay: 0.0001
  warmup_steps: 250
  schedule: cosine
  clip_grad_norm: 10.0
