#!/usr/bin/env bash
# The prepared device run of issue 19: one command, <= 9 minutes on one H100 with 16 CPU cores, no
# network. Synthetic KITTI-format data (made, or read with --data) -> Parquet shards -> stage 1 at the
# paper's input size (1280x384, batch 8; kitti_monojsg.yaml) for a fixed time budget -> stage 2 (the
# joint cost-volume refinement; kitti_monojsg_stage2.yaml) -> infer refined and unrefined on val ->
# KITTI AP|R40 and the depth report -> OUT/device_run.json and OUT/device_run.md.
#
#   scripts/device_run.sh [--out DIR] [--data DIR] [--frames N] [--stage1-s S] [--stage2-s S] [--smoke]
#
# --smoke: tiny sizes (8 frames, a narrow model, 2 iterations per stage) on a CPU in about a minute;
# the test suite runs it (tests/test_device_run.py) so that the script is never broken.
# Every step is a `monojsg` command; each resumes (a finished step is skipped when rerun).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${MONOJSG_PYTHON:-$ROOT/.venv/bin/python}"
OUT="runs/device_run"
DATA=""
FRAMES=720
S1_BUDGET=240      # seconds of stage-1 training (the schedule is sized for it: see S1_ITERS)
S2_BUDGET=100      # seconds of stage-2 training
SMOKE=0
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT="$2"; shift 2 ;;
    --data) DATA="$2"; shift 2 ;;
    --frames) FRAMES="$2"; shift 2 ;;
    --stage1-s) S1_BUDGET="$2"; shift 2 ;;
    --stage2-s) S2_BUDGET="$2"; shift 2 ;;
    --smoke) SMOKE=1; shift ;;
    -h|--help) sed -n 2,13p "$0"; exit 0 ;;
    *) echo "device_run.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
M() { "$PY" -m monojsg "$@"; }
mkdir -p "$OUT"
T0=$(date +%s)
NPROC=$(nproc 2>/dev/null || echo 4)
WORKERS=$(( NPROC > 1 ? NPROC - 1 : 1 ))
if [ "$SMOKE" = 1 ]; then
  FRAMES=8; VALFRAC=0.25; IMG="320x96"; WORKERS=1; LOADER_WORKERS=0
  S1_ITERS=2; S2_ITERS=2; S1_BUDGET=600; S2_BUDGET=600; BATCH=2; THREADS="--threads 1"; WARMUP=0
  SIZE="[96,320]"
  TINY=(model.heads.head_conv=8 "model.backbone.channels=[8,8,16,16,32,32]" model.refine.num_candidates=8
        "model.refine.roi_size=[6,6]" model.refine.hidden_channels=8 model.refine.semantic_channels=4
        model.refine.top_k=5 optim.warmup_iters=1)
else
  VALFRAC=0.13334; IMG="1242x375"; LOADER_WORKERS=$(( WORKERS > 12 ? 12 : WORKERS ))
  # iterations sized for the budget on an H100 (bf16, batch 8, 1280x384); the time budget stops earlier if slower
  S1_ITERS=1500; S2_ITERS=600; BATCH=8; THREADS=""; WARMUP=1
  SIZE="[384,1280]"
  TINY=()
fi

# 1. data: synthetic KITTI-format scenes and their shards (read from --data when given)
if [ -z "$DATA" ]; then
  DATA="$OUT/data"
  [ -f "$DATA/ImageSets/val.txt" ] || M synth kitti --out-dir "$DATA" --frames "$FRAMES" --val-fraction "$VALFRAC" \
      --image-size "$IMG" --workers "$WORKERS" --resume --no-progress
fi
for split in train val; do
  [ -f "$DATA/shards/$split/manifest.json" ] || M preprocess kitti --root-path "$DATA" --out-dir "$DATA/shards/$split" \
      --split "$split" --workers "$WORKERS" --resume --no-progress
done
T_DATA=$(date +%s)

COMMON=("data.train_shards=$DATA/shards/train" data.val_shards=null "data.loader.input_size=$SIZE"
        "data.batch_size=$BATCH" "data.num_workers=$LOADER_WORKERS" train.val_every=0 train.progress=false
        train.tensorboard=false model.heads.heading_roi=true "${TINY[@]}")
# 2. stage 1 at the paper's input size (the crop heading head: the centre head does not learn from
#    scratch on the synthetic scenes, docs/training.md), cosine schedule sized to the budget
S1="$OUT/stage1"
if [ ! -f "$S1/summary.json" ]; then
  R=(); [ -f "$S1/last.pt" ] && R=(--resume)
  M train kitti_monojsg --work-dir "$S1" $THREADS "${R[@]}" --set "${COMMON[@]}" "train.max_iters=$S1_ITERS" \
      "train.time_budget_s=$S1_BUDGET" optim.schedule=cosine optim.warmup_iters=100 train.ckpt_every=500 "${TINY[@]}"
fi
T_S1=$(date +%s)
# 3. stage 2: the refinement trained jointly with the detector (paper), from stage 1
S2="$OUT/stage2"
if [ ! -f "$S2/summary.json" ]; then
  R=(); [ -f "$S2/last.pt" ] && R=(--resume)
  M train kitti_monojsg_stage2 --work-dir "$S2" $THREADS "${R[@]}" --set "${COMMON[@]}" "model.init_from=$S1/last.pt" \
      "train.max_iters=$S2_ITERS" "train.time_budget_s=$S2_BUDGET" optim.lr=1e-3 optim.schedule=cosine \
      optim.warmup_iters=20 train.ckpt_every=200 "${TINY[@]}"
fi
T_S2=$(date +%s)
# 4. infer on val, refined (with the depth report) and unrefined, then KITTI AP|R40
M infer "$S2/last.pt" --shards "$DATA/shards/val" --out-dir "$OUT/infer_refined" --depth-report --batch-size "$BATCH" \
    --warmup "$WARMUP" $THREADS --no-progress > "$OUT/infer_refined.log"
M infer "$S2/last.pt" --shards "$DATA/shards/val" --out-dir "$OUT/infer_unrefined" --no-refine --batch-size "$BATCH" \
    --warmup "$WARMUP" $THREADS --no-progress > "$OUT/infer_unrefined.log"
for r in refined unrefined; do
  M eval kitti --gt-dir "$DATA/training/label_2" --ids "$DATA/ImageSets/val.txt" --pred-dir "$OUT/infer_$r" \
      --classes Car --json "$OUT/eval_$r.json" --quiet > "$OUT/eval_$r.log"
done
T_END=$(date +%s)

# 5. one JSON and one Markdown table
"$PY" - "$OUT" "$SMOKE" "$T0" "$T_DATA" "$T_S1" "$T_S2" "$T_END" <<'PYEOF'
import json, sys
from pathlib import Path

out, smoke = Path(sys.argv[1]), sys.argv[2] == "1"
t0, t_data, t_s1, t_s2, t_end = (int(v) for v in sys.argv[3:8])
load = lambda p: json.loads((out / p).read_text())

def ap(ev, metric, diff, overlap):
    """Car AP|R40 (%) from `monojsg eval kitti --json` (its flat keys, e.g. Car_3d_moderate_R40_loose)."""
    return ev["flat"].get(f"Car_{metric}_{diff}_R40_{overlap}")

s1, s2 = load("stage1/summary.json"), load("stage2/summary.json")
rep = load("infer_refined/depth_report.json")
tim = {r: load(f"infer_{r}/timing.json") for r in ("refined", "unrefined")}
ev = {r: load(f"eval_{r}.json") for r in ("refined", "unrefined")}
rows = {}
for r in ("unrefined", "refined"):
    rows[r] = {
        "median_abs_dz_m": rep.get("median_abs_err_before_m" if r == "unrefined" else "median_abs_err_after_m"),
        "mean_abs_dz_m": rep.get("mean_abs_err_before_m" if r == "unrefined" else "mean_abs_err_after_m"),
        **{f"car_{m}_{d}_r40_{o}": ap(ev[r], m, d, o) for m in ("3d", "bev") for d in ("easy", "moderate", "hard")
           for o in ("loose", "strict")},
        "model_ms_per_image": tim[r].get("model_ms_mean"), "frames": tim[r].get("frames"),
    }
summary = {
    "smoke": smoke, "device": tim["refined"].get("device"),
    "seconds": {"data": t_data - t0, "stage1": t_s1 - t_data, "stage2": t_s2 - t_s1, "infer_eval": t_end - t_s2,
                "total": t_end - t0},
    "stage1": {"iterations": s1["iterations"], "stopped_by_time_budget": s1.get("stopped_by_time_budget"),
               "train_seconds": s1["seconds"], "final_loss": (s1.get("final") or {}).get("loss")},
    "stage2": {"iterations": s2["iterations"], "stopped_by_time_budget": s2.get("stopped_by_time_budget"),
               "train_seconds": s2["seconds"], "final_loss": (s2.get("final") or {}).get("loss")},
    "depth_report": {k: rep.get(k) for k in ("matched", "detection_proposals", "median_rel_change", "frac_improved",
                                             "frac_target_in_grid", "mean_step_m", "head_noc_l1")},
    "results": rows,
}
(out / "device_run.json").write_text(json.dumps(summary, indent=2))

def f(v, fmt=".2f"):
    return "n/a" if v is None else format(v, fmt)

rel = summary["depth_report"]["median_rel_change"]
md = [f"# device run ({'smoke, ' if smoke else ''}{summary['device']}, {summary['seconds']['total']} s)", "",
      f"stage 1: {s1['iterations']} iterations in {s1['seconds']:.0f} s; stage 2: {s2['iterations']} iterations "
      f"in {s2['seconds']:.0f} s; val: {rows['refined']['frames']} frames, {rep.get('matched')} proposals matched "
      f"(2D IoU >= 0.5); median |dz| change {f(None if rel is None else 100 * rel, '+.1f')} %", "",
      "| | median \\|dz\\| (m) | mean \\|dz\\| (m) | Car 3D AP@0.5 E/M/H | Car BEV AP@0.5 E/M/H | Car 3D AP@0.7 M | ms/img |",
      "|---|---|---|---|---|---|---|"]
for r in ("unrefined", "refined"):
    x = rows[r]
    md.append(f"| {r} | {f(x['median_abs_dz_m'], '.3f')} | {f(x['mean_abs_dz_m'], '.3f')} | "
              f"{f(x['car_3d_easy_r40_loose'])} / {f(x['car_3d_moderate_r40_loose'])} / {f(x['car_3d_hard_r40_loose'])} | "
              f"{f(x['car_bev_easy_r40_loose'])} / {f(x['car_bev_moderate_r40_loose'])} / {f(x['car_bev_hard_r40_loose'])} | "
              f"{f(x['car_3d_moderate_r40_strict'])} | {f(x['model_ms_per_image'], '.1f')} |")
(out / "device_run.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
PYEOF
