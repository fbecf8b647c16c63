# MonoJSG stage 1 on Waymo (sources as in kitti_monojsg.yaml; paper = Sec. 5.1, Waymo).
# Paper: the FRONT camera, every 3rd frame of the v1.2 training set (52,386 images), 960x640.
# Shards (the camera and the frame stride are preprocessing choices, recorded in manifest.json):
#   monojsg preprocess waymo --root-path WOD --split training --camera FRONT --frame-stride 3 \
#       --out-dir runs/shards/waymo_front_s3/train
#   monojsg preprocess waymo --root-path WOD --split validation --camera FRONT --frame-stride 1 \
#       --out-dir runs/shards/waymo_front_s3/val
# Stage 2: waymo_monojsg_stage2.yaml.
_base_: kitti_monojsg.yaml
data:
  train_shards: runs/shards/waymo_front_s3/train  # FRONT camera, --frame-stride 3 (paper)
  val_shards: runs/shards/waymo_front_s3/val      # FRONT camera, every frame (the official validation set)
  loader:
    input_size: [640, 960]                      # paper: images downsampled to 960x640 (1920x1280 scaled by 0.5)
    max_objects: 50                             # as KITTI (official max_objs)
    flip_prob: 0.5                              # as KITTI (the paper names no other augmentation)
    depth_range: [1.0, 75.0]                    # ours: Waymo labels reach 75 m; the KITTI 60 m filter is KITTI's
train:
  max_iters: 98220                              # paper: 15 epochs x 52,386 images / batch 8
  ckpt_every: 6548                              # every epoch
  val_every: 0                                  # Waymo metrics: monojsg eval waymo; the KITTI-protocol AP at the end
