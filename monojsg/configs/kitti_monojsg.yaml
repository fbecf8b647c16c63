# MonoJSG stage 1 (the proposal detector + dense NOC head) on KITTI, as the paper trains it.
# Stage 2 (the cost-volume refinement): kitti_monojsg_stage2.yaml, which derives from this file.
#
# Sources, named beside every value:
#   paper     = Lian, Li, Chen, "MonoJSG", CVPR 2022 (arXiv 2203.08563), Sec. 5.1 and Tables 4-6
#   official  = the released code, configs/centernet3d/nocs/centernet3d_nocs_kitti.py
#               (../shared/reference/official_code_notes.md §3.3)
#   MonoDLE   = Ma et al., CVPR 2021 (the paper follows its proposal losses)
#   ours      = a choice of this project where neither says anything (reason given)
# Shards: monojsg preprocess kitti --root-path KITTI --split train|val --out-dir runs/shards/kitti/<split>
# (the 3DOP split: 3,712 train / 3,769 val images).
seed: 0
model:
  classes: [Car, Pedestrian, Cyclist]           # paper: the three KITTI classes
  backbone:
    name: dla34                                 # paper: DLA-34 (CenterNet)
    pretrained: null                            # paper / official: ImageNet DLA-34 (a local dla34-ba72cf86.pth; never downloaded)
  heads:
    head_conv: 256                              # CenterNet / MonoDLE DLA-34 head width
    heading_roi: false                          # MonoDLE: 12-bin heading at the centre cell
    noc_uncertainty: true                       # ours: uncertainty-weighted reprojection loss (docs/training.md)
  loss:
    depth: 1.0                                  # paper Eq. 3 (Laplacian)
    noc: 10.0                                   # official: NOC L1 weight 10
  decode:
    max_detections: 50                          # official: at most 50 objects (max_objs)
    score_threshold: 0.01                       # ours (heatmap score)
data:
  train_shards: runs/shards/kitti/train
  val_shards: runs/shards/kitti/val
  batch_size: 8                                 # official: 8 per GPU on 1 GPU (the paper gives no batch size)
  num_workers: 8
  val_batch_size: 8
  loader:
    input_size: [384, 1280]                     # paper: 1280x384 (official pads 375x1242 to 384x1248)
    max_objects: 50                             # official: max_objs = 50
    flip_prob: 0.5                              # official: horizontal flip (0.5), the only augmentation
    photometric: false                          # official: no photometric augmentation
    depth_range: [1.0, 60.0]                    # official stage 1: labels with z <= 60 m (remove_hard_instance_level=1)
optim:
  lr: 4.0e-3                                    # paper: 4e-3 (official: 3e-4)
  weight_decay: 1.0e-5                          # official
  grad_clip: 35.0                               # official: max-norm 35
  warmup_iters: 500                             # ours: a 500-iteration linear warm-up (as the official MonoRUn config); the official MonoJSG config has none, at its 13x smaller lr 3e-4
  warmup_ratio: 0.001                           # ours (as MonoRUn)
  schedule: step                                # official: x0.1 step decays
  milestones: [0.8, 0.9]                        # official: at 80 % and 90 % of the run (epochs 16 and 18 of 20)
  gamma: 0.1                                    # official
train:
  max_iters: 41760                              # paper: 90 epochs; 90 x 3,712 images / batch 8
  log_every: 50
  ckpt_every: 2320                              # every 5 epochs
  keep_checkpoints: 3
  val_every: 4640                               # every 10 epochs
  amp: auto                                     # ours: bf16 autocast on CUDA, off on CPU (train.amp)
  channels_last: auto                           # ours: NHWC on CUDA
  cudnn_benchmark: true                         # ours: fixed input size, so autotuning pays
  deterministic: false                          # ours: deterministic kernels are slow on CUDA and forbid cudnn.benchmark
