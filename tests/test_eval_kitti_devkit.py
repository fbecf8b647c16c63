"""Equality with the devkit's Python port on a crowded synthetic label/result folder.

The expected text below is what ``kitti-object-eval-python`` (OpenPCDet's
``kitti_object_eval_python``: ``get_official_eval_result`` for Car, Pedestrian, Cyclist, its rotated
IoU run under numba's CUDA simulator) printed for the files this test writes
(``synth_dataset(100, n_objects=15, seed=3, crowded=True)``, 100 frames). The port is not a
dependency; if the synthetic generator or the geometry's projection change, the files change and
the expected text has to be regenerated with the port (see docs/evaluation.md).
"""

from __future__ import annotations

from monojsg.evaluation.kitti import evaluate_kitti_dirs
from monojsg.testing.kitti_eval import synth_dataset, write_dataset

PORT_REPORT = """\
Car AP@0.70, 0.70, 0.70:
bbox AP:49.4880, 55.4487, 57.4665
bev  AP:24.2763, 26.2184, 27.8508
3d   AP:17.5935, 16.9791, 17.8696
aos  AP:45.32, 52.01, 54.25
Car AP_R40@0.70, 0.70, 0.70:
bbox AP:50.6406, 54.1622, 56.4018
bev  AP:21.0206, 22.3199, 23.3981
3d   AP:13.0379, 13.2683, 14.0459
aos  AP:45.45, 50.30, 52.63
Car AP@0.70, 0.50, 0.50:
bbox AP:49.4880, 55.4487, 57.4665
bev  AP:38.7560, 45.6733, 47.7287
3d   AP:35.3931, 38.4936, 44.8639
aos  AP:45.32, 52.01, 54.25
Car AP_R40@0.70, 0.50, 0.50:
bbox AP:50.6406, 54.1622, 56.4018
bev  AP:38.8322, 44.7561, 48.9821
3d   AP:32.6712, 38.0278, 41.8247
aos  AP:45.45, 50.30, 52.63
Pedestrian AP@0.50, 0.50, 0.50:
bbox AP:56.7037, 50.2261, 52.6129
bev  AP:16.4856, 10.1718, 10.6483
3d   AP:16.2338, 8.5761, 9.0656
aos  AP:51.96, 47.11, 48.89
Pedestrian AP_R40@0.50, 0.50, 0.50:
bbox AP:53.6996, 49.9182, 52.2642
bev  AP:9.5767, 8.8021, 9.4426
3d   AP:9.1292, 6.9272, 7.3456
aos  AP:48.73, 45.18, 47.22
Pedestrian AP@0.50, 0.25, 0.25:
bbox AP:56.7037, 50.2261, 52.6129
bev  AP:36.7311, 31.8483, 33.5942
3d   AP:30.0231, 30.5058, 32.5640
aos  AP:51.96, 47.11, 48.89
Pedestrian AP_R40@0.50, 0.25, 0.25:
bbox AP:53.6996, 49.9182, 52.2642
bev  AP:33.3601, 29.2793, 31.2868
3d   AP:27.6249, 26.6820, 28.8965
aos  AP:48.73, 45.18, 47.22
Cyclist AP@0.50, 0.50, 0.50:
bbox AP:20.3857, 63.2003, 64.6546
bev  AP:6.9170, 18.6362, 19.9042
3d   AP:6.4394, 15.4468, 16.1886
aos  AP:20.38, 62.86, 63.72
Cyclist AP_R40@0.50, 0.50, 0.50:
bbox AP:16.2793, 61.7333, 65.4130
bev  AP:5.1301, 15.8890, 16.8843
3d   AP:3.5417, 12.5065, 13.8924
aos  AP:16.25, 61.41, 64.38
Cyclist AP@0.50, 0.25, 0.25:
bbox AP:20.3857, 63.2003, 64.6546
bev  AP:17.6948, 40.0626, 42.6012
3d   AP:17.3701, 39.8169, 42.4264
aos  AP:20.38, 62.86, 63.72
Cyclist AP_R40@0.50, 0.25, 0.25:
bbox AP:16.2793, 61.7333, 65.4130
bev  AP:13.7946, 35.8665, 40.6221
3d   AP:12.8482, 35.6975, 39.1825
aos  AP:16.25, 61.41, 64.38
"""


def test_report_equals_python_port(tmp_path):
    gt, dt = synth_dataset(100, n_objects=15, seed=3, crowded=True)
    write_dataset(gt, dt, tmp_path / "gt", tmp_path / "pred")
    ours = evaluate_kitti_dirs(tmp_path / "gt", tmp_path / "pred").format_report()
    assert ours.splitlines() == PORT_REPORT.splitlines()
