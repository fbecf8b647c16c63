"""``monojsg report``: table values against independent per-object computations, coverage numbers,
``--compare`` after a margin change, bounded memory, the page in headless Chromium, the DuckDB
queries of docs/report.md (run with pyarrow), and the real KITTI / Waymo fixture shards."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from monojsg.cli import main
from monojsg.geometry import noc_to_camera, points_in_boxes, project
from monojsg.report import build_report, mask_stats
from monojsg.report.aggregate import COVERAGE_EDGES, COVERAGE_THRESHOLDS
from monojsg.schema import ShardReader, mask_to_rle, rle_to_mask


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """6 synthetic KITTI-format frames (the embedded default), one with a corrupt label line."""
    root = tmp_path_factory.mktemp("synth") / "kitti"
    assert main(["synth", "kitti", "--out-dir", str(root), "--frames", "6", "--workers", "1", "--seed", "3"]) == 0
    label = root / "training" / "label_2" / "000004.txt"
    label.write_text(label.read_text() + "Car 0.0 0 not-a-number\n")
    return root


def _preprocess(root: Path, out: Path, *extra: str) -> Path:
    argv = ["preprocess", "kitti", "--root-path", str(root), "--out-dir", str(out), "--workers", "1",
            "--on-error", "skip", *extra]  # fmt: skip
    assert main(argv) == 0
    return out


@pytest.fixture(scope="module")
def synth_shards(synth_root, tmp_path_factory) -> Path:
    return _preprocess(synth_root, tmp_path_factory.mktemp("shards") / "m010")


@pytest.fixture(scope="module")
def synth_report(synth_shards, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("report")
    s = build_report(synth_shards, out, progress=False)
    return out, s


# --- reference (independent, per object, from the decoded records) ----------------------------


def _kitti_difficulty(h: float, occ: int, trunc: float) -> str:
    if occ <= 0 and trunc <= 0.15 and h > 40:
        return "easy"
    if occ <= 1 and trunc <= 0.3 and h > 25:
        return "moderate"
    if occ <= 2 and trunc <= 0.5 and h > 25:
        return "hard"
    return "ignored"


def _reference_rows(shards: Path) -> list[dict]:
    reader = ShardReader(shards)
    rows = []
    for fi in range(len(reader)):
        rec = reader[fi]
        H, W = rec.image_height, rec.image_width
        rr, cc = np.mgrid[0:H, 0:W]
        for k in range(rec.num_objects):
            cls = str(rec.obj_class[k])
            x1, y1, x2, y2 = rec.obj_box2d[k]
            m = rle_to_mask(rec.obj_mask_rle[k], H, W)
            inside = m & (cc >= x1) & (cc <= x2) & (rr >= y1) & (rr <= y2)
            sel = rec.noc_obj_index == k
            noc = rec.noc_xyz[sel].astype(np.float64)
            loc, dims, ry = rec.obj_location[k], rec.obj_dims_hwl[k], rec.obj_rotation_y[k]
            if sel.any():
                uv, _ = project(noc_to_camera(noc, loc, dims, ry), rec.P2)
                resid = float(np.mean(np.hypot(*(uv - rec.noc_uv[sel]).T)))
                std = noc.std(0)
            else:
                resid, std = None, [None] * 3
            if cls == "DontCare":
                n_cam = 0
            else:
                _, ins = points_in_boxes(rec.lidar_xyz.astype(np.float64), loc[None], dims[None], np.array([ry]))
                n_cam = int(ins.sum())
            rows.append({
                "frame_id": rec.frame_id, "frame_index": fi, "object": k, "class": cls,
                "difficulty": "-" if cls == "DontCare" else _kitti_difficulty(y2 - y1, rec.obj_occluded[k],
                                                                             rec.obj_truncated[k]),
                "depth": loc[2], "distance": None if cls == "DontCare" else float(np.linalg.norm(loc - [0, dims[0] / 2, 0])),
                "box2d_height": y2 - y1, "box2d_area": (x2 - x1) * (y2 - y1), "num_noc": int(rec.obj_num_noc[k]),
                "num_lidar_points": int(rec.obj_num_lidar_points[k]), "num_lidar_in_camera": n_cam,
                "mask_area": int(m.sum()), "mask_in_box_fraction": inside.sum() / m.sum() if m.any() else None,
                "noc_std_x": std[0], "noc_std_y": std[1], "noc_std_z": std[2], "reproj_residual_px": resid,
            })  # fmt: skip
    return rows


def _assert_tables_equal_reference(objects: pa.Table, ref: list[dict]) -> None:
    got = objects.to_pylist()
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        for key, v in r.items():
            if v is None:
                assert g[key] is None, (key, g, r)
            elif isinstance(v, str):
                assert g[key] == v, (key, g[key], v)
            else:
                assert g[key] == pytest.approx(float(v), rel=1e-6, abs=1e-6), (key, r["frame_id"], r["object"])


def test_tables_equal_independent_computation(synth_shards, synth_report):
    out, _ = synth_report
    objects = pq.read_table(out / "objects.parquet")
    ref = _reference_rows(synth_shards)
    assert sum(r["num_noc"] > 0 for r in ref) > 10
    _assert_tables_equal_reference(objects, ref)
    # the targets of 'monojsg preprocess' reproject exactly (float32 storage): residual ≈ 0
    res = objects.column("reproj_residual_px").drop_null().to_numpy()
    assert res.max() < 1e-3
    frames = pq.read_table(out / "frames.parquet").to_pylist()
    reader = ShardReader(synth_shards)
    done = [f for f in frames if not f["skipped"]]
    assert [f["frame_id"] for f in done] == reader.frame_ids
    for f in done:
        rec = reader.by_frame_id(f["frame_id"])
        care = rec.obj_class != "DontCare"
        assert f["num_objects"] == care.sum() and f["num_dontcare"] == (~care).sum()
        assert f["num_noc"] == len(rec.noc_obj_index) and f["num_lidar_in_image"] == len(rec.lidar_xyz)
        assert f["num_objects_with_noc"] == int((rec.obj_num_noc[care] > 0).sum())
    skipped = [f for f in frames if f["skipped"]]
    assert [f["frame_id"] for f in skipped] == ["000004"] and "000004.txt" in skipped[0]["skip_reason"]


def test_residual_sees_a_moved_sample(synth_shards, tmp_path):
    """Shift one object's stored uv by (3, 4) px: its residual becomes 5 px, the others stay ≈ 0."""
    from monojsg.schema import Manifest, ShardEntry, write_shard

    reader = ShardReader(synth_shards)
    recs = [reader[i] for i in range(len(reader))]
    rec = next(r for r in recs if (r.obj_num_noc > 20).any())
    k = int(np.argmax(rec.obj_num_noc))
    rec.noc_uv = rec.noc_uv.copy()
    rec.noc_uv[rec.noc_obj_index == k] += np.float32([3.0, 4.0])
    d = tmp_path / "moved"
    d.mkdir()
    digest = write_shard(d / "s.parquet", recs)
    Manifest("kitti", "x", {}, "test", [ShardEntry("s.parquet", [r.frame_id for r in recs], len(recs), digest)]).write(d)
    out = tmp_path / "rep"
    build_report(d, out, progress=False)
    t = pq.read_table(out / "objects.parquet").to_pylist()
    hit = [r for r in t if r["frame_id"] == rec.frame_id and r["object"] == k][0]
    assert hit["reproj_residual_px"] == pytest.approx(5.0, abs=1e-3)
    assert hit["suspicion"] >= 1 and "residual" in hit["suspicion_reason"]
    others = [r["reproj_residual_px"] for r in t if r is not hit and r["reproj_residual_px"] is not None]
    assert max(others) < 1e-3
    summary = json.loads((out / "summary.json").read_text())
    first = summary["galleries"]["suspicious0"][0]
    assert (first["frame_id"], first["object"]) == (rec.frame_id, k)


def test_mask_stats_against_decoded_masks():
    rng = np.random.default_rng(1)
    H, W = 23, 31
    masks, boxes = [], []
    for _ in range(12):
        m = rng.random((H, W)) < rng.uniform(0, 0.6)
        m[0, 0] = rng.random() < 0.5  # masks starting with a run of ones
        masks.append(m)
        x1, y1 = rng.uniform(-3, W / 2), rng.uniform(-3, H / 2)
        boxes.append([x1, y1, x1 + rng.uniform(0, W), y1 + rng.uniform(0, H)])
    masks.append(np.zeros((H, W), bool))
    boxes.append([0, 0, 5, 5])
    rles = [mask_to_rle(m) for m in masks]
    runs = np.concatenate(rles)
    run_obj = np.repeat(np.arange(len(rles)), [len(r) for r in rles])
    area, inside = mask_stats(runs, run_obj, np.full(len(rles), H), np.array(boxes), len(rles))
    rr, cc = np.mgrid[0:H, 0:W]
    for m, b, a, i in zip(masks, boxes, area, inside):
        assert a == m.sum()
        assert i == (m & (cc >= b[0]) & (cc <= b[2]) & (rr >= b[1]) & (rr <= b[3])).sum()


def test_coverage_numbers_are_in_the_tables(synth_report):
    out, summary = synth_report
    o = pq.read_table(out / "objects.parquet").filter(pc.field("class") != "DontCare")
    depth = o.column("depth").to_numpy()
    n = o.column("num_noc").to_numpy()
    cov = summary["sets"][0]["coverage"]
    assert sum(cov["objects"]) == len(o)
    for b, (lo, hi) in enumerate(zip(COVERAGE_EDGES[:-1], COVERAGE_EDGES[1:])):
        last = b == len(COVERAGE_EDGES) - 2
        in_bin = ((depth >= lo) | (b == 0)) & ((depth < hi) | last)
        assert cov["objects"][b] == in_bin.sum()
        for t in COVERAGE_THRESHOLDS:
            k = int((in_bin & (n >= t)).sum())
            assert cov[f"with_ge_{t}"][b] == k
            share = cov[f"share_ge_{t}"][b]
            assert (share is None) if not in_bin.any() else share == pytest.approx(k / in_bin.sum())
    # the HTML table prints the same shares
    page = (out / "index.html").read_text()
    b = int(np.argmax(cov["objects"]))
    assert f"{100 * cov['share_ge_10'][b]:.0f} %" in page


def test_compare_finds_the_objects_a_margin_change_changed(synth_root, synth_shards, tmp_path):
    # the synthetic scenes have nothing beside the objects, so a wider box finds no new points;
    # a box without margin loses the returns on its surface that the 0.1 m margin keeps
    tight = _preprocess(synth_root, tmp_path / "m000", "--box-margin", "0.0")
    out = tmp_path / "cmp"
    assert main(["report", str(tight), "--compare", str(synth_shards), "--out-dir", str(out), "--no-progress",
                 "--names", "margin 0.0", "margin 0.1"]) == 0  # fmt: skip
    a = pq.read_table(out / "objects.parquet").to_pylist()
    ref_b = {(r["frame_id"], r["object"]): r["num_noc"] for r in _reference_rows(synth_shards)}
    changed = {(r["frame_id"], r["object"]): r["num_noc"] - ref_b[(r["frame_id"], r["object"])]
               for r in a if r["class"] != "DontCare" and r["num_noc"] != ref_b[(r["frame_id"], r["object"])]}  # fmt: skip
    assert changed, "a margin change should change some NOC counts"
    assert all(v < 0 for v in changed.values())  # a smaller box only loses samples
    summary = json.loads((out / "summary.json").read_text())
    ch = summary["changes"]
    assert ch["changed"] == len(changed)
    got = {(r["frame_id"], r["object"]): r["delta"] for r in ch["rows"]}
    assert got == changed
    deltas = [abs(r["delta"]) for r in ch["rows"]]
    assert deltas == sorted(deltas, reverse=True)
    t = pq.read_table(out / "compare_changes.parquet")
    assert t.num_rows == len(changed)
    state = _page_check(out / "index.html", tmp_path)  # both sets' plots and galleries load
    assert state["bad"] == [] and state["errors"] == [] and state["images"] >= 8
    page = (out / "index.html").read_text()
    assert "margin 0.0" in page and "margin 0.1" in page and "changed the most" in page
    assert len(summary["sets"]) == 2 and summary["sets"][1]["name"] == "margin 0.1"


def test_duckdb_queries_of_the_docs(synth_report):
    """The two DuckDB queries of docs/report.md, run with their pyarrow equivalents."""
    out, _ = synth_report
    doc = (Path(__file__).resolve().parents[1] / "docs" / "report.md").read_text()
    assert "GROUP BY class, depth_bin" in doc and "ORDER BY suspicion DESC" in doc
    o = pq.read_table(out / "objects.parquet")
    # query 1: NOC coverage per class and 10 m depth bin
    care = o.filter(pc.field("class") != "DontCare")
    bins = pc.multiply(pc.floor(pc.divide(care.column("depth"), 10.0)), 10.0)
    t = care.append_column("depth_bin", bins).append_column(
        "ge10", pc.cast(pc.greater_equal(care.column("num_noc"), 10), pa.int64())
    )
    g = t.group_by(["class", "depth_bin"]).aggregate([("num_noc", "count"), ("ge10", "mean"), ("num_noc", "approximate_median")])
    assert sum(g.column("num_noc_count").to_pylist()) == care.num_rows
    # query 2: the 20 most suspicious objects, with the viz command's frame id
    top = o.sort_by([("suspicion", "descending")]).slice(0, 20)
    assert top.column("suspicion").to_pylist() == sorted(o.column("suspicion").to_pylist(), reverse=True)[:20]


# --- scale: memory flat at 10× data --------------------------------------------------------

_MEM_SCRIPT = textwrap.dedent(
    """
    import json, sys, tracemalloc
    import pyarrow as pa
    from monojsg.report import build_report
    tracemalloc.start()
    build_report(sys.argv[1], sys.argv[2], progress=False, html=False)
    _, peak = tracemalloc.get_traced_memory()
    print(json.dumps({"python_peak": peak, "arrow_peak": pa.default_memory_pool().max_memory()}))
    """
)


def _peak(shards: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, "-c", _MEM_SCRIPT, str(shards), str(out)], capture_output=True, text=True,
                         check=True)  # fmt: skip
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_memory_flat_at_ten_times_the_data(synth_shards, tmp_path):
    from monojsg.bench.report import repeat_shard_set

    small = repeat_shard_set(synth_shards, tmp_path / "x1", 20, frames_per_shard=8, row_group_frames=4)
    big = repeat_shard_set(synth_shards, tmp_path / "x10", 200, frames_per_shard=8, row_group_frames=4)
    assert len(ShardReader(big)) == 10 * len(ShardReader(small))
    p1 = _peak(small, tmp_path / "r1")
    p10 = _peak(big, tmp_path / "r10")
    assert pq.read_metadata(tmp_path / "r10" / "objects.parquet").num_rows == 10 * pq.read_metadata(
        tmp_path / "r1" / "objects.parquet").num_rows  # fmt: skip
    # flat: at most 1 MB more at 10× (measured: +0.13 MB Python, +0.19 MB Arrow on ≈ 22 / 5 MB peaks; keeping
    # as much as one row group (≈ 1.2 MB of lidar here) or ~10 % of the objects' rows per frame would fail)
    for key in ("python_peak", "arrow_peak"):
        assert p10[key] - p1[key] <= 1e6, (key, p1, p10)


# --- the page in headless Chromium -------------------------------------------------------------

_CHECK_SCRIPT = """<script>
window.__errors = [];
window.addEventListener('error', function (e) { window.__errors.push(String(e.message || e.target.src)); }, true);
window.addEventListener('load', function () {
  var bad = [];
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i];
    if (!(im.complete && im.naturalWidth > 0)) bad.push(im.getAttribute('src'));
  }
  var p = document.createElement('pre');
  p.id = '__check';
  p.textContent = JSON.stringify({images: document.images.length, bad: bad, errors: window.__errors});
  document.body.appendChild(p);
});
</script>"""


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def _page_check(index: Path, tmp_path: Path) -> dict:
    exe = _chromium()
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("no Chromium under CI: .ci/run installs the system package 'chromium'")
        pytest.skip("no Chromium on this machine (.ci/run installs it: apt-get install chromium)")
    page = index.read_text()
    assert "http://" not in page and "https://" not in page and "<script" not in page  # self-contained, no JS
    check = index.with_name("__check.html")
    check.write_text(page.replace("</head>", _CHECK_SCRIPT + "</head>", 1))
    try:
        res = subprocess.run(
            [exe, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run", "--disable-extensions",
             "--allow-file-access-from-files", f"--user-data-dir={tmp_path / 'chromium-profile'}",
             "--virtual-time-budget=10000", "--dump-dom", check.as_uri()],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        check.unlink()
    assert res.returncode == 0, res.stderr[-2000:]
    dom = res.stdout
    start = dom.index('<pre id="__check">') + len('<pre id="__check">')
    import html

    return json.loads(html.unescape(dom[start : dom.index("</pre>", start)]))


def test_page_renders_in_headless_chromium(synth_report, tmp_path):
    out, summary = synth_report
    state = _page_check(out / "index.html", tmp_path)
    n_img = (out / "index.html").read_text().count("<img ")
    assert state["images"] == n_img >= 6, state
    assert state["bad"] == [] and state["errors"] == [], state
    # the galleries label each crop with frame id and object index; the viz command opens that frame
    items = summary["galleries"]["random0"]
    assert items and all(f"--frame-id {it['frame_id']}" in it["command"] for it in items)
    page = (out / "index.html").read_text()
    for it in items:
        assert it["caption"][0].startswith(f"#{it['object']} ") and it["caption"][1] == it["frame_id"]
        assert f"{it['caption'][0]}<br>{it['frame_id']}" in page


# --- real samples ---------------------------------------------------------------------------


def test_report_on_the_kitti_samples(kitti_sample_root, tmp_path):
    shards = _preprocess(kitti_sample_root, tmp_path / "kitti")
    out = tmp_path / "rep"
    assert main(["report", str(shards), "--out-dir", str(out), "--no-progress"]) == 0
    objects = pq.read_table(out / "objects.parquet")
    assert objects.num_rows == 37  # 8 frames: 18 objects and 19 DontCare (../shared/data/README.md)
    _assert_tables_equal_reference(objects, _reference_rows(shards))
    state = _page_check(out / "index.html", tmp_path)
    assert state["bad"] == [] and state["errors"] == []
    # "what did --box-margin 0.2 change?" on real scans: the wider boxes only gain samples
    wide = _preprocess(kitti_sample_root, tmp_path / "kitti_m020", "--box-margin", "0.2")
    cmp = tmp_path / "cmp"
    assert main(["report", str(wide), "--compare", str(shards), "--out-dir", str(cmp), "--no-progress", "--no-html"]) == 0
    ch = json.loads((cmp / "summary.json").read_text())["changes"]
    assert ch["matched"] == 18 and ch["changed"] > 0 and all(r["delta"] > 0 for r in ch["rows"])


def test_report_on_waymo_fixture_shards(tmp_path):
    from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

    root = tmp_path / "v2"
    write_synthetic_segment(root, "training", "1000000000000000001_0000_000_0020_000", SyntheticConfig(seed=0, num_frames=3))
    write_synthetic_segment(root, "training", "1000000000000000002_0000_000_0020_000",
                            SyntheticConfig(seed=3, num_frames=3, quirks=True))  # fmt: skip
    shards = tmp_path / "shards"
    assert main(["preprocess", "waymo", "--root-path", str(root), "--out-dir", str(shards), "--no-progress"]) == 0
    out = tmp_path / "rep"
    assert main(["report", str(shards), "--out-dir", str(out), "--no-progress"]) == 0
    objects = pq.read_table(out / "objects.parquet")
    assert set(objects.column("difficulty").to_pylist()) <= {"LEVEL_1", "LEVEL_2"}
    assert set(objects.column("source_type").to_pylist()) <= {"TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"}
    ref = _reference_rows(shards)
    for r in ref:
        r.pop("difficulty")
    _assert_tables_equal_reference(objects, ref)
    assert (out / "img" / "coverage.png").is_file() and (out / "img" / "gallery" / "random0_sheet.png").is_file()


def test_suspicion_rules():
    from monojsg.report.tables import suspicion_scores

    cls = np.array(["Car", "Car", "Car", "Car", "DontCare", "Pedestrian"], dtype=object)
    depth = np.array([10.0, 10.0, 45.0, 12.0, 10.0, 20.0])
    bh = np.array([80.0, 80.0, 80.0, 60.0, 80.0, 120.0])
    occ = np.array([0, 0, 0, 0, -1, 0])
    trunc = np.zeros(6)
    n = np.array([2, 300, 2, 200, 0, 150])
    resid = np.array([1e-5, 1e-5, 1e-5, 2.0, np.nan, 1e-5])
    mask = np.array([3000.0, 3000, 3000, 3000, 0, 200])
    box = np.array([4000.0, 4000, 4000, 4000, 4000, 4000])
    s, why = suspicion_scores(cls, depth, bh, occ, trunc, n, resid, mask, box, np.ones(6, bool))
    assert s[0] >= 1 and "2 NOC for a near (10 m), 80-px object (labelled unoccluded)" == why[0]
    assert s[1] < 1 and why[1] is None  # well covered
    assert s[2] < 1  # far: few samples are expected
    assert s[3] == pytest.approx(4.0) and "residual 2.00 px" in why[3]
    assert s[4] == 0 and why[4] is None  # DontCare never
    assert s[5] == pytest.approx(0.3 * 4000 / 200) and "visible mask 5 % of its 2D box" in why[5]
    s2, _ = suspicion_scores(cls, depth, bh, occ, trunc, n, resid, mask, box, np.zeros(6, bool))
    assert s2[5] < 1  # Waymo: occlusion not labelled, a small mask is no contradiction


def test_extra_count_columns_pass_through(synth_shards, tmp_path):
    """A shard column ``obj_num_*`` the report does not know (a dataset's own count) comes through as ``num_*``."""
    from monojsg.schema import Manifest, ShardEntry, sha256_file

    man = Manifest.read(synth_shards)
    d = tmp_path / "extra"
    d.mkdir()
    entries = []
    for e in man.shards:
        t = pq.read_table(synth_shards / e.file)
        doubled = [[2 * v for v in row] for row in t.column("obj_num_lidar_points").to_pylist()]
        if "obj_num_lidar_points_in_box" in t.column_names:  # the schema's own column (Waymo's count)
            t = t.drop_columns(["obj_num_lidar_points_in_box"])
        t = t.append_column("obj_num_lidar_points_in_box", pa.array(doubled, pa.list_(pa.int32())))
        pq.write_table(t.replace_schema_metadata(pq.read_schema(synth_shards / e.file).metadata), d / e.file)
        entries.append(ShardEntry(e.file, e.frame_ids, e.num_rows, sha256_file(d / e.file)))
    Manifest(man.dataset, man.split, man.config, man.code_version, entries, man.skipped).write(d)
    build_report(d, tmp_path / "rep", progress=False, html=False)
    o = pq.read_table(tmp_path / "rep" / "objects.parquet")
    assert o.column("num_lidar_points_in_box").to_pylist() == [2 * v for v in o.column("num_lidar_points").to_pylist()]


def test_bad_input_names_the_file_and_leaves_nothing(synth_shards, tmp_path, capsys):
    assert main(["report", str(tmp_path), "--out-dir", str(tmp_path / "r0"), "--no-progress"]) == 2
    assert "manifest not found" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(synth_shards, bad)
    shard = next(bad.glob("*.parquet"))
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    out = tmp_path / "r1"
    assert main(["report", str(bad), "--out-dir", str(out), "--no-progress"]) == 2
    assert shard.name in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())  # no table, no temporary file
