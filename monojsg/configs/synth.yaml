# The embedded default (synthetic KITTI-format scenes, `monojsg synth kitti`) at reduced
# resolution: trains on a CPU in minutes. Same model (DLA-34) with lighter heads.
_base_: kitti.yaml
model:
  heads:
    head_conv: 64
    heading_roi: true         # heading from 2D-box crops: the centre head does not learn from scratch here (docs/training.md)
  decode:
    max_detections: 30
data:
  train_shards: runs/quickstart/shards/train
  val_shards: runs/quickstart/shards/val
  batch_size: 4
  num_workers: 1
  val_batch_size: 4
  loader:
    input_size: [128, 416]    # (H, W): 1242×375 scaled by 1/3 and padded
    max_objects: 20
    flip_prob: 0.5
optim:
  lr: 2.0e-3
  warmup_iters: 30
  schedule: cosine
train:
  max_iters: 300
  log_every: 10
  ckpt_every: 100
  val_every: 0                # validate at the end
  amp: false
