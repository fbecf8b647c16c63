"""`scripts/device_run.sh --smoke`: the prepared device run, end to end on a CPU at tiny sizes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "device_run.sh"


def test_device_run_smoke(tmp_path):
    out = tmp_path / "dr"
    env = {**os.environ, "MONOJSG_PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(["bash", str(SCRIPT), "--smoke", "--out", str(out)], env=env, capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "device_run.json").read_text())
    assert s["smoke"] is True and s["stage1"]["iterations"] == 2 and s["stage2"]["iterations"] == 2
    assert set(s["results"]) == {"refined", "unrefined"} and s["results"]["refined"]["frames"] == 2
    assert s["results"]["refined"]["car_3d_moderate_r40_loose"] is not None  # evaluated (AP 0 for a 2-step model)
    assert s["results"]["refined"]["model_ms_per_image"] > 0
    md = (out / "device_run.md").read_text()
    assert "| refined |" in md and "| unrefined |" in md
