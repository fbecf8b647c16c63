"""``monojsg export CKPT --onnx OUT``: the detector with the refinement as one ONNX graph."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_overrides

HELP = "export a trained model (detector + cost-volume refinement) to ONNX"
DESCRIPTION = """\
Export a checkpoint of `monojsg train` as one ONNX graph: the DLA-34 detector, the decoding (peaks,
top-K, 3D boxes in the input camera frame) and, for a stage-2 checkpoint, the whole refinement (ROI
align and the cost-volume sampling with grid_sample, the candidate grid, the refinement network and
the soft-argmax), with the refined depth written into the top-K boxes.

Inputs: image [B, 3, H, W] (the loader's normalised input image at data.loader.input_size: resized,
padded, ImageNet mean/std) and P2 [B, 3, 4] of that input image. Outputs (all [B, k, ...], sorted by
score): score, heat_score, cls, indices, box2d, center_3d, dims, alpha, rotation_y, location, depth
(refined), prior_depth. B and H x W are fixed at export. The map back to the original image and the
score threshold are outside the graph (monojsg.models.export.outputs_to_kitti). See docs/refinement.md.

OUT.json records the inputs, outputs, classes, input size and the checkpoint. --check runs the
written graph in onnxruntime on a synthetic batch and prints the largest differences to PyTorch.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", metavar="CKPT", help="checkpoint written by `monojsg train` (stage 1 or 2)")
    p.add_argument("--onnx", required=True, metavar="OUT", help="the .onnx file to write")
    p.add_argument("--no-refine", action="store_true", help="export the detector alone (stage-2 checkpoint)")
    p.add_argument("--batch-size", type=int, default=1, help="fixed batch size of the graph")
    p.add_argument("--input-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="input size (default: the checkpoint's data.loader.input_size)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (grid_sample needs >= 16)")
    add_overrides(p, "override a config value of the checkpoint, e.g. model.refine.top_k=50")
    p.add_argument("--check", action="store_true", help="run the graph in onnxruntime and compare with PyTorch")


def run(args: argparse.Namespace) -> int:
    import json
    import os
    import sys
    import time
    from pathlib import Path

    import torch

    from monojsg.models import build_model
    from monojsg.models.export import INPUT_NAMES, OUTPUT_NAMES, export_onnx
    from monojsg.train.checkpoint import CheckpointError, load_model_weights, open_checkpoint

    try:
        ckpt, cfg = open_checkpoint(args.checkpoint, args.overrides)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.no_refine:
        cfg.model.refine.enabled = False
    size = tuple(args.input_size) if args.input_size else tuple(cfg.data.loader.get("input_size", (384, 1280)))
    if size[0] % 32 or size[1] % 32:
        print(f"error: input size {size}: H and W must be multiples of 32 (DLA-34)", file=sys.stderr)
        return 2
    if cfg.model.refine.enabled and cfg.model.refine.test_time_settings():
        print(f"error: model.refine {cfg.model.refine.test_time_settings()} are diagnostics (test-time inputs that read "
              "lidar or labels); export takes the method's own NOC and boxes", file=sys.stderr)  # fmt: skip
        return 2
    model = build_model(cfg.model)
    load_model_weights(model, ckpt["model"], args.checkpoint)
    model.eval()
    t0 = time.perf_counter()
    try:
        wrapper = export_onnx(model, args.onnx, size, args.batch_size, refine=cfg.model.refine.enabled, opset=args.opset)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    meta = {"checkpoint": str(args.checkpoint), "onnx": str(args.onnx), "opset": args.opset,
            "refine": wrapper.refine, "batch_size": args.batch_size, "input_size": list(size),
            "inputs": {"image": [args.batch_size, 3, *size], "P2": [args.batch_size, 3, 4]},
            "outputs": list(OUTPUT_NAMES), "num_detections": wrapper.num_detections, "classes": list(cfg.model.classes),
            "score_threshold": cfg.model.decode.score_threshold, "mean": list(cfg.data.loader.get("mean", (0.485, 0.456, 0.406))),
            "std": list(cfg.data.loader.get("std", (0.229, 0.224, 0.225))), "input_names": list(INPUT_NAMES)}  # fmt: skip
    msg = f"export: {args.onnx} ({os.path.getsize(args.onnx) / 2**20:.1f} MB, refine={'on' if wrapper.refine else 'off'}, " \
          f"{args.batch_size}x3x{size[0]}x{size[1]}) in {time.perf_counter() - t0:.1f} s"  # fmt: skip
    if args.check:
        import numpy as np
        import onnxruntime as ort

        from monojsg.testing.fake_batch import make_fake_batch

        batch = make_fake_batch(args.batch_size, size[0], size[1], seed=0)
        with torch.no_grad():
            ref = [t.numpy() for t in wrapper(batch["image"], batch["P2"].float())]
        sess = ort.InferenceSession(str(args.onnx), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"image": batch["image"].numpy(), "P2": batch["P2"].float().numpy()})
        diffs = {n: float(np.max(np.abs(a.astype(np.float64) - b)) / max(1e-6, float(np.max(np.abs(b)))))
                 for n, a, b in zip(OUTPUT_NAMES, got, ref)}  # fmt: skip
        meta["check_max_rel_diff"] = diffs
        same = bool(np.array_equal(got[OUTPUT_NAMES.index("indices")], ref[OUTPUT_NAMES.index("indices")]))
        meta["check_same_top_k"] = same
        msg += f"\ncheck (onnxruntime vs PyTorch, synthetic batch): same top-K {same}; max relative difference " + \
               ", ".join(f"{n} {d:.1e}" for n, d in diffs.items())  # fmt: skip
    side = Path(str(args.onnx) + ".json")
    tmp = side.with_name(f".{side.name}.tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.replace(side)
    print(msg)
    return 0
