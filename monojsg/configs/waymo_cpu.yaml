# Waymo stage 1 on a CPU: the paper's model and losses (waymo_monojsg.yaml) at 288x192 input
# instead of 960x640, batch 2 and 200 iterations on 2 threads, so that a first Waymo model trains in
# minutes on a laptop. It demonstrates the whole path on real data; it is not a trained detector
# (the paper trains 98,220 iterations of batch 8 at 960x640 on a GPU: waymo_monojsg.yaml).
# Time on 2 cores: README "Waymo" (the command and the measured minutes).
_base_: waymo_monojsg.yaml
model:
  heads:
    head_conv: 64                               # ours: lighter heads, as synth.yaml
    heading_roi: true                           # ours: heading from 2D-box crops; the centre-cell head does not learn in a short run (docs/training.md)
data:
  batch_size: 2
  num_workers: 1
  val_batch_size: 2
  loader:
    input_size: [192, 288]                      # (H, W): the FRONT camera's 1920x1280 scaled by 3/20 (about the pixels of kitti_cpu.yaml)
    max_objects: 30
optim:
  lr: 2.0e-3                                    # ours (synth.yaml: 2e-3 at batch 4)
  warmup_iters: 30
  schedule: cosine
train:
  max_iters: 200                                # 400 images: a demonstration on real data, not a trained detector
  log_every: 10
  ckpt_every: 100
  val_every: 0                                  # validate once at the end
  threads: 2                                    # torch CPU threads (monojsg train --threads overrides)
