"""monojsg: the reference open implementation of MonoJSG (CVPR 2022).

Sub-packages
------------
- ``monojsg.geometry``       the one geometry contract (frames, boxes, NOC, flip); imports nothing of ours.
- ``monojsg.schema``         the versioned Parquet shard schema, manifest and mask RLE.
- ``monojsg.preprocessing``  one-time jobs: KITTI / Waymo → shards (installed from ``preprocessing/``).
- ``monojsg.datasets``       streaming shard loaders and training targets (from ``datasets/``).
- ``monojsg.models``         DLA-34 CenterNet detector and the cost-volume refinement (never reads files).
- ``monojsg.train``          the training program (from ``train/``).
- ``monojsg.evaluation``     KITTI AP|R40 / AP|R11 and Waymo AP/APH, in numpy.
- ``monojsg.visualization``  sanity pictures.
- ``monojsg.storage``        local paths and object stores.
- ``monojsg.report``         ``monojsg report``: a whole shard set as tables, plots and galleries.
- ``monojsg.synth``          the embedded defaults: synthetic KITTI-format scenes, synthetic Waymo v2 segments.
- ``monojsg.bench``          benchmarks, one module per measured stage (``monojsg bench …``).
- ``monojsg.diagnostics``    what limits a trained model, and the refinement's controlled test-time inputs.
- ``monojsg.testing``        fixtures of the tests and benches (fake batches, known-geometry shards, local S3).
- ``monojsg.cli``            the ``monojsg`` command (nothing imports it).

No product sub-package imports ``bench``, ``diagnostics``, ``testing`` or ``cli``; the allowed
imports are the table in ``docs/architecture.md`` (checked by ``tests/test_house.py``).
"""

__version__ = "0.1.0"
