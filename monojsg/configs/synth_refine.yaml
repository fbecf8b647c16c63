# Stage 2 on the embedded default: the cost-volume refinement trained jointly with the detector,
# starting from the stage-1 run (pass model.init_from=WORK_DIR_OF_STAGE_1/last.pt).
# The refinement's own options are model.refine.* (docs/refinement.md).
_base_: synth.yaml
model:
  refine:
    enabled: true
    # not in the paper (issue 19): the residual p^ - p in candidate steps and its alignment score;
    # the paper's raw p, p^ channels alone do not let the network read depth from the NOC
    # (monojsg diagnose refine-net; docs/refinement.md)
    residual_input: true
optim:
  lr: 5.0e-4
  warmup_iters: 10
train:
  max_iters: 100
  ckpt_every: 50
