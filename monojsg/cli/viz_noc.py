"""``monojsg viz noc``: per-frame sanity pictures of NOC targets, masks, boxes and a BEV."""

from __future__ import annotations

import argparse

HELP = "pictures of NOC targets, visible masks, 3D boxes and a bird's-eye view per frame"
DESCRIPTION = (
    "Per frame a PNG: (a) NOC samples as dots coloured by (x, y, z) -> RGB, (b) visible masks and projected "
    "3D boxes (a cross marks the front face), (c) a bird's-eye view of lidar points, boxes and NOC samples. "
    "Predictions (KITTI result files) can be overlaid in amber. --grid makes a contact sheet; --export-3d "
    "writes .ply (open3d) and .glb (trimesh) files that open in any 3D viewer."
)


#: Width (px) of one frame in the --grid contact sheet.
SHEET_CELL_WIDTH = 900


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("shards", help="shard directory written by 'monojsg preprocess' (or one of its manifest files)")
    p.add_argument("--split", default=None,
                   help="the split to read when the directory holds several (train and val written into one folder)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--frame-id", nargs="+", help="frame id(s) to draw")
    sel.add_argument("--index", type=int, nargs="+", help="frame index(es) in manifest order")
    sel.add_argument("--sample", type=int, help="draw N frames picked at random (deterministic with --seed)")
    p.add_argument("--seed", type=int, default=0, help="seed of --sample")
    p.add_argument("--out-dir", required=True, help="folder for the PNG (and 3D) files")
    p.add_argument("--pred-dir", help="KITTI result folder (<frame_id>.txt) to overlay")
    p.add_argument(
        "--score-threshold",
        type=float,
        default=0.3,
        help="hide --pred-dir predictions scoring below this (the header says how many were hidden); 0 shows all",
    )
    p.add_argument("--class", dest="classes", nargs="+", help="only draw these classes (e.g. Car Pedestrian)")
    p.add_argument("--grid", metavar="RxC",
                   help="also write noc_grid.png, a contact sheet of the first R×C drawn frames (e.g. 3x2), each "
                        "with its text drawn larger so that it stays legible at the sheet's size; boxes are "
                        "labelled #object and each frame's header lists its objects")  # fmt: skip
    p.add_argument("--export-3d", action="store_true", help="also write <id>_points.ply, <id>_boxes.ply and <id>.glb")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    import cv2
    from tqdm import tqdm

    from monojsg.geometry import DataFormatError, read_kitti_label, result_file_name
    from monojsg.schema import ShardError, ShardReader
    from monojsg.visualization import contact_sheet, export_frame_glb, export_frame_ply, render_frame
    from monojsg.visualization.frames import SHEET_LEGEND, sheet_text_scale
    from monojsg.visualization.select import select_indices

    grid = None
    if args.grid:
        try:
            grid = tuple(int(v) for v in args.grid.lower().split("x"))
            if len(grid) != 2 or min(grid) < 1:
                raise ValueError
        except ValueError:
            print(f"error: --grid must look like 3x2, got {args.grid!r}", file=sys.stderr)
            return 2

    try:
        reader = ShardReader(args.shards, split=args.split)
        idx = select_indices(reader, args.frame_id, args.index, args.sample if args.sample else None, args.seed)
    except (ShardError, KeyError, IndexError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sheet_cells, written = [], []
    hidden_total = 0
    for i in tqdm(idx, desc="viz noc", unit="frame", disable=len(idx) < 3):
        rec = reader[i]
        pred = None
        if args.pred_dir:
            path = Path(args.pred_dir) / result_file_name(rec.frame_id)
            try:
                pred = read_kitti_label(path, with_score=None) if path.exists() else None
            except DataFormatError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            if pred is not None and args.classes:
                pred = pred[[c in args.classes for c in pred.cls]]
        hidden = 0
        if pred is not None and len(pred):
            keep = ~(pred.score < args.score_threshold)  # a result file without scores (NaN) is shown whole
            hidden = int((~keep).sum())
            pred = pred[keep]
            hidden_total += hidden
        pic = render_frame(rec, pred, args.classes, hidden_predictions=hidden)
        stem = rec.frame_id.replace("/", "_")
        path = out / f"noc_{stem}.png"
        cv2.imwrite(str(path), pic, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        written.append(path)
        if grid and len(sheet_cells) < grid[0] * grid[1]:
            sheet_cells.append(render_frame(rec, pred, args.classes, hidden_predictions=hidden, index_labels=True,
                                            text_scale=sheet_text_scale(pic.shape[1], SHEET_CELL_WIDTH)))  # fmt: skip
        if args.export_3d:
            written += export_frame_ply(rec, out, stem)
            written.append(export_frame_glb(rec, out, stem))
    reader.close()
    if grid and sheet_cells:
        sheet = contact_sheet(sheet_cells, *grid, cell_width=SHEET_CELL_WIDTH, legend=SHEET_LEGEND)
        path = out / "noc_grid.png"
        cv2.imwrite(str(path), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        written.append(path)
    for p in written:
        print(p)
    if args.pred_dir:
        print(f"predictions below --score-threshold {args.score_threshold:g} hidden: {hidden_total}")
    return 0
