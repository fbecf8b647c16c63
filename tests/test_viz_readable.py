"""Pictures people can read: labels that do not overprint, a registered text halo, headers that wrap
instead of clipping, sizes that scale with the image, viz energy without NOC, --score-threshold."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from test_viz import _record, _shard_dir

from monojsg.cli import main
from monojsg.geometry import KittiObjects, write_kitti_label
from monojsg.schema import Manifest, ShardEntry, write_shard
from monojsg.visualization.draw import Style, header_bar, place_labels, put_text, rects_overlap, text_size


def test_place_labels_never_overlap():
    rng = np.random.default_rng(0)
    for _ in range(20):
        k = int(rng.integers(2, 25))
        x1 = rng.uniform(0, 1100, k)
        y1 = rng.uniform(120, 220, k)  # crowded: every box on the same band, as on a road
        anchors = np.stack([x1, y1, x1 + rng.uniform(10, 80, k), y1 + rng.uniform(10, 60, k)], -1)
        sizes = np.stack([rng.uniform(60, 200, k), np.full(k, 16.0)], -1)
        rects = place_labels(anchors, sizes, (1242, 375))
        for a, b in itertools.combinations(rects, 2):
            assert not rects_overlap(a, b)
        assert (rects[:, 0] >= 0).all() and (rects[:, 2] <= 1242).all() and (rects[:, 1] >= 0).all()
        np.testing.assert_allclose(rects[:, 2] - rects[:, 0], sizes[:, 0])
    # an uncrowded label sits right above its box
    r = place_labels(np.array([[100.0, 100, 150, 140]]), np.array([[80.0, 16]]), (400, 300))[0]
    assert r[0] == 100 and r[3] <= 100 and r[3] >= 95


def test_text_halo_is_registered_with_the_text():
    """The black halo must not run ahead of the white glyphs (the old halo was a thicker copy whose
    glyph advance grew with the stroke width: a ghost '…00' beside long headers)."""
    text = "kitti training frame 000001 | Car 1, Cyclist 1, Truck 1 | NOC samples 100 | legend legend legend"
    for scale, th in ((0.5, 1), (0.8, 2)):
        img = np.full((60, 1400, 3), 128, np.uint8)
        put_text(img, text, (10, 40), (255, 255, 255), scale, th)
        g = img[..., 0].astype(int)
        bright = np.flatnonzero((g > 220).any(0))
        dark = np.flatnonzero((g < 30).any(0))
        assert dark.max() <= bright.max() + th + 2 and dark.min() >= bright.min() - th - 2
        assert text_size(text, scale, th)[0] >= bright.max() - 10


def test_header_wraps_instead_of_clipping():
    segs = [f"segment number {i} with some words" for i in range(8)]
    for width in (400, 900, 3000):
        style = Style.for_width(width)
        bar = header_bar(width, [segs], style)
        bright = np.flatnonzero((bar[..., 0] > 150).any(0))
        assert bright.max() < width - 3  # nothing reaches (or is cut at) the right edge
        lines = (bar.shape[0] - max(6, int(6 * style.unit))) // style.line_height
        assert lines >= (3 if width == 400 else 1)


def test_style_scales_with_the_image():
    kitti, waymo = Style.for_width(1242), Style.for_width(1920)
    assert waymo.font > kitti.font and waymo.line > kitti.line and waymo.dot >= kitti.dot
    assert waymo.font / kitti.font == 1920 / 1242
    assert Style.for_width(320).font >= 0.42  # small pictures stay legible


def test_viz_energy_without_noc_says_so_and_writes_nothing(tmp_path, capsys):
    rec = _record()
    m = 0
    rec.noc_obj_index, rec.noc_uv = rec.noc_obj_index[:m], rec.noc_uv[:m]
    rec.noc_xyz, rec.noc_depth = rec.noc_xyz[:m], rec.noc_depth[:m]
    rec.obj_num_noc = np.zeros(1, np.int32)
    d = tmp_path / "shards"
    d.mkdir()
    digest = write_shard(d / "s.parquet", [rec])
    Manifest("kitti", "val", {}, "test", [ShardEntry("s.parquet", [rec.frame_id], 1, digest)]).write(d)
    out = tmp_path / "viz"
    assert main(["viz", "energy", str(d), "--index", "0", "--out-dir", str(out), "--min-samples", "5"]) == 0
    assert "000001: no object with ≥ 5 NOC samples; nothing written" in capsys.readouterr().out
    assert not out.exists() or not any(out.iterdir())


def test_score_threshold_hides_low_scores_and_says_how_many(tmp_path, capsys):
    d = _shard_dir(tmp_path)
    rec = _record()
    n = 31
    loc = np.repeat(rec.obj_location, n, 0) + np.stack([np.linspace(-3, 3, n), np.zeros(n), np.zeros(n)], -1)
    score = np.r_[0.9, np.full(n - 1, 0.0007)]
    pred = KittiObjects(
        cls=np.array(["Car"] * n, dtype=object), truncated=np.zeros(n), occluded=np.zeros(n, np.int64),
        alpha=np.zeros(n), box2d=np.repeat(rec.obj_box2d, n, 0), dims_hwl=np.repeat(rec.obj_dims_hwl, n, 0),
        location=loc, rotation_y=np.full(n, 0.4), score=score,
    )  # fmt: skip
    preds = tmp_path / "pred"
    preds.mkdir()
    write_kitti_label(preds / "000001.txt", pred, with_score=True)
    amber = {}
    for thr in ("0.3", "0"):
        out = tmp_path / f"viz{thr}"
        assert main(["viz", "noc", str(d), "--frame-id", "000001", "--out-dir", str(out), "--pred-dir", str(preds),
                     "--score-threshold", thr]) == 0  # fmt: skip
        text = capsys.readouterr().out
        assert f"hidden: {30 if thr == '0.3' else 0}" in text
        pic = cv2.imread(str(out / "noc_000001.png"))
        amber[thr] = int((np.abs(pic.astype(int) - (0, 215, 255)).sum(-1) < 60).sum())
    assert 0 < amber["0.3"] < amber["0"] / 3


def test_bev_extent_fits_the_objects_with_rings_to_the_farthest_rounded_up():
    from monojsg.visualization.draw import BevCanvas, bev_extent

    truck = np.array([[-1.5, 64.0], [1.5, 64.0], [1.5, 73.1], [-1.5, 73.1]])  # frame 000001's truck, 69 m
    x_range, z_range, step = bev_extent(truck)
    assert step == 10 and z_range == (0.0, pytest.approx(84.0)) and x_range[1] >= 30 / 70 * 84
    canvas = BevCanvas(x_range, z_range, scale=750 / z_range[1], ring_step=step)
    px = canvas.to_px(truck)
    assert (px[:, 1] > 0.03 * canvas.height).all() and (px >= 0).all() and (px[:, 0] < canvas.width).all()
    assert canvas._rings == [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0]
    near = np.array([[-0.5, 6.0], [0.5, 6.0], [0.5, 8.2], [-0.5, 8.2]])  # an 8 m scene: rings every 2 m to 10 m
    _, z_near, step_near = bev_extent(near)
    assert step_near == 2 and z_near[1] == pytest.approx(10.5)
    wide = np.array([[-25.0, 5.0], [25.0, 5.0]])  # objects far to the side widen the view
    assert bev_extent(wide)[0] == (-26.0, 26.0)
    assert bev_extent(np.zeros((0, 2)))[1][1] == pytest.approx(73.5)  # nothing to fit: KITTI's 70 m


def _bar_height(img: np.ndarray) -> int:
    """Rows of the grey (32) header bars above a picture: up to the first row that is mostly image."""
    grey = (img == 32).all(-1).mean(1)  # text never covers 70 % of a row
    return int(np.argmax(grey < 0.3))


def _bright_runs(band: np.ndarray, level: int = 150) -> list[int]:
    """Heights of the runs of rows of ``band`` that hold text (pixels brighter than ``level``)."""
    rows = (band.max(axis=(1, 2)) > level).astype(int)
    runs, n = [], 0
    for r in rows:
        if r:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs + ([n] if n else [])


def test_real_frames_truck_in_view_and_sheet_text_as_large_as_the_pictures(kitti_sample_root, tmp_path, capsys):
    from monojsg.preprocessing.kitti import preprocess_kitti

    split = tmp_path / "two.txt"
    split.write_text("000001\n000002\n")
    shards = tmp_path / "shards"
    preprocess_kitti(kitti_sample_root, shards, split=str(split), progress=False, log=lambda m: None)
    out = tmp_path / "viz"
    assert main(["viz", "noc", str(shards), "--index", "0", "1", "--grid", "1x2", "--out-dir", str(out)]) == 0
    pic = cv2.imread(str(out / "noc_000001.png"))
    sheet = cv2.imread(str(out / "noc_grid.png"))
    header = _bar_height(pic)
    assert header == pic.shape[0] - 2 * 375  # two 375-px image panels below it
    bev = pic[header:, 1242:]
    truck = (np.abs(bev.astype(int) - (40, 110, 40)).sum(-1) < 10)  # CLASS_COLOURS["Truck"]
    rows = np.flatnonzero(truck.any(1))
    assert len(rows) and rows.min() > 20, "the 69 m truck runs off the top of the bird's-eye view"
    label = (np.abs(bev.astype(int) - (73, 200, 73)).sum(-1) < 30)  # its label (readable() of the colour)
    assert label[: rows.min()].any(1).sum() >= 6 or label[rows.max():].any(1).sum() >= 6
    full = _bright_runs(pic[:header])[0]
    legend, cell_first = _bright_runs(sheet[: _bar_height(sheet), :900])[:2]
    assert cell_first >= 0.8 * full, (cell_first, full)  # shrunk 2x without the fix
    assert legend >= 0.8 * full
