"""The quick start end to end at tiny sizes: every stage runs, the stages are numbered once, and no
Python warning is raised by the project's modules (turned into errors here) or printed at all."""

from __future__ import annotations

import re

import pytest

from monojsg.cli import main


@pytest.mark.filterwarnings("error::Warning:monojsg")
def test_quickstart_stages_run_numbered_once_without_warnings(tmp_path, capfd):
    out = tmp_path / "qs"
    rc = main(["quickstart", "--out-dir", str(out), "--frames", "4", "--val-fraction", "0.5", "--workers", "1",
               "--train-iters", "2", "--refine-iters", "1",
               "--set", "data.loader.input_size=[64,192]", "data.batch_size=2", "data.num_workers=0"])  # fmt: skip
    printed = capfd.readouterr()
    assert rc == 0, printed.err[-3000:]
    text = printed.out + printed.err
    assert "Warning" not in text, [ln for ln in text.splitlines() if "Warning" in ln]
    headers = re.findall(r"^== (\d+)\. ", printed.out, flags=re.M)
    assert headers == [str(i) for i in range(1, len(headers) + 1)], headers  # 1. 2. 3. …, each once
    assert len(headers) >= 10  # data, pictures, report, two trainings, inference and evaluation
    assert "verdict: every stage ran" in printed.out
    assert (out / "report" / "index.html").is_file() and (out / "viz" / "noc_grid.png").is_file()
