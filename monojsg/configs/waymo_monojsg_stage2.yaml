# MonoJSG stage 2 on Waymo: the refinement of kitti_monojsg_stage2.yaml on the Waymo data of
# waymo_monojsg.yaml (FRONT camera, frame stride 3, 960x640), from the Waymo stage-1 checkpoint.
_base_: waymo_monojsg.yaml
model:
  init_from: runs/waymo_monojsg/last.pt         # official recipe: stage 2 loads the stage-1 weights
  freeze_detector: false                        # official: joint training
  refine:
    enabled: true
    num_candidates: 32                          # paper Table 6
    sampling: adaptive                          # paper
    lam: 0.1                                    # ours (no value in the paper)
    roi_size: [14, 14]                          # official
    features: geo+semantic                      # paper Table 5
    residual_input: true                        # ours (issue 19, docs/refinement.md)
    top_k: 20                                   # official
    iou_threshold: 0.5                          # paper
optim:
  lr: 3.0e-4                                    # official stage 2
  warmup_iters: 0                               # official
train:
  max_iters: 32740                              # ours: 5 epochs (1/3 of stage 1, as the KITTI stage 2 is a fine-tune; the paper gives no Waymo stage-2 length)
