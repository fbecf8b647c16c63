# MonoJSG stage 2 on KITTI: the joint semantic + geometric cost-volume refinement, trained jointly
# with the detector from the stage-1 checkpoint (sources as in kitti_monojsg.yaml):
#   monojsg train kitti_monojsg_stage2 --set model.init_from=runs/kitti_monojsg/last.pt
_base_: kitti_monojsg.yaml
model:
  init_from: runs/kitti_monojsg/last.pt         # official: stage 2 loads the stage-1 weights (load_from)
  freeze_detector: false                        # official: everything trained jointly, one optimizer
  refine:
    enabled: true
    num_candidates: 32                          # paper Table 6: D = 32 (official: 18)
    sampling: adaptive                          # paper: dz = lambda * sigma_z (official: fixed 0.2 m)
    lam: 0.1                                    # ours: the paper gives no lambda; +-1.6 sigma_z at D = 32
    roi_size: [14, 14]                          # official: RoIAlign 14x14 (the paper gives no size)
    features: geo+semantic                      # paper Table 5: the joint volume
    residual_input: true                        # ours (issue 19): p^ - p in candidate steps + its score; without it the network does not read the NOC (docs/refinement.md)
    top_k: 20                                   # official: top-20 proposals per image
    iou_threshold: 0.5                          # paper: 2D IoU > 0.5 (official: 0.2)
    gt_jitter: true                             # official: jittered GT boxes as positives
    detach_geometry: true                       # official: NOC, boxes and geometry detached
    loss_weight: 1.0                            # official: weight 1 (paper: Laplacian, Eq. 3)
data:
  loader:
    depth_range: [1.0, 75.0]                    # official stage 2 keeps all labels (no z <= 60 m filter)
optim:
  lr: 3.0e-4                                    # official stage 2 (a fine-tune; the paper's 4e-3 is its stage-1 value)
  warmup_iters: 0                               # official: no warm-up
  schedule: step
  milestones: [0.8, 0.9]                        # official: epochs 16 and 18 of 20
train:
  max_iters: 46400                              # official: 20 x RepeatDataset(5) epochs = 100 passes x 3,712 / batch 8
  ckpt_every: 2320
  val_every: 4640
