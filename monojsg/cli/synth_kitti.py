"""``monojsg synth kitti``: generate the embedded default dataset (synthetic KITTI-format scenes)."""

from __future__ import annotations

import argparse
import json

from monojsg.cli.args import add_progress

HELP = "generate synthetic KITTI-format scenes (rendered images, simulated HDL-64E lidar, labels)"
DESCRIPTION = (
    "Write D/training/{image_2,calib,label_2,velodyne,planes} and D/ImageSets/{train,val,trainval}.txt in "
    "the exact KITTI object-benchmark format: ray-cast images through the real KITTI P2, a simulated "
    "64-beam HDL-64E scan at KITTI's mounting, the real Tr_velo_to_cam / R0_rect, and 15-field labels. "
    "Same seed and arguments give byte-identical files whatever --workers is. See docs/synth.md."
)


def parse_image_size(text: str) -> tuple[int, int]:
    """``'1242x375'`` → ``(1242, 375)`` (width × height)."""
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1242x375, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out-dir", required=True, help="root D of the KITTI tree to write")
    parser.add_argument("--frames", type=int, default=100, help="number of training frames")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (frame i uses (seed, split, i))")
    parser.add_argument("--val-fraction", type=float, default=0.25, help="fraction of frames listed in ImageSets/val.txt")
    parser.add_argument("--image-size", type=parse_image_size, default=(1242, 375), metavar="WxH",
                        help="image size; P0-P3 are rescaled from the real 1242x375 calibration")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (the output does not depend on it)")
    parser.add_argument("--testing-frames", type=int, default=0, help="also write an unlabelled D/testing split")
    parser.add_argument("--keep-meshes", action="store_true",
                        help="also write training/meshes/XXXXXX.npz (camera-frame object meshes, for checks)")
    parser.add_argument("--resume", action="store_true", help="skip frames whose files all exist")
    add_progress(parser)
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    import sys

    from monojsg.synth import format_summary, generate_kitti

    try:
        summary = generate_kitti(
            args.out_dir,
            frames=args.frames,
            seed=args.seed,
            val_fraction=args.val_fraction,
            image_size=args.image_size,
            workers=args.workers,
            progress=not args.no_progress,
            keep_meshes=args.keep_meshes,
            testing_frames=args.testing_frames,
            resume=args.resume,
        )
    except (ValueError, OSError) as exc:
        print(f"monojsg synth kitti: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0
