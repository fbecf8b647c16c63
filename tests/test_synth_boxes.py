"""`monojsg synth kitti` never writes a 2D box of zero width or height (issue 16, point 4)."""

from __future__ import annotations

import numpy as np


def _random_hit_ids(seed: int, height: int = 40, width: int = 64) -> tuple[np.ndarray, int]:
    """A hit-id image with blobs, one-row and one-column strips, single pixels and occluders."""
    rng = np.random.default_rng(seed)
    ids = np.where(rng.random((height, width)) < 0.5, -1, 0)
    k = int(rng.integers(1, 12))
    for obj in range(k):
        kind = rng.integers(4)
        r, c = int(rng.integers(height)), int(rng.integers(width))
        if kind == 0:  # a blob
            ids[r : r + int(rng.integers(1, 8)), c : c + int(rng.integers(1, 8))] = obj + 1
        elif kind == 1:  # one row (the seed-5 frame-23 case: 21 pixels in row 178)
            ids[r, c : c + int(rng.integers(1, 25))] = obj + 1
        elif kind == 2:  # one column
            ids[r : r + int(rng.integers(1, 25)), c] = obj + 1
        else:  # scattered single pixels, possibly on a diagonal
            n = int(rng.integers(1, 4))
            ids[(r + np.arange(n)) % height, (c + np.arange(n)) % width] = obj + 1
    return ids, k + int(rng.integers(0, 2))  # sometimes an object with no pixel at all


def test_visible_boxes_never_degenerate_over_many_seeds():
    from monojsg.synth.labels import visible_boxes

    seen_rejected = seen_kept = 0
    for seed in range(400):
        ids, K = _random_hit_ids(seed)
        boxes, counts, labelled = visible_boxes(ids, K)
        for k in range(K):
            ys, xs = np.nonzero(ids == k + 1)
            assert counts[k] == xs.size
            if xs.size:  # the box is the extent of the object's pixel centres
                assert boxes[k].tolist() == [xs.min(), ys.min(), xs.max(), ys.max()]
            spans = xs.size > 0 and xs.max() > xs.min() and ys.max() > ys.min()
            assert labelled[k] == spans, (seed, k)
        kept = boxes[labelled]
        assert np.all(kept[:, 2] > kept[:, 0]) and np.all(kept[:, 3] > kept[:, 1]), seed
        seen_rejected += int((~labelled & (counts > 0)).sum())
        seen_kept += int(labelled.sum())
    assert seen_rejected > 50 and seen_kept > 50  # both cases were exercised


def test_seed5_frame23_has_no_degenerate_box():
    """The reported case: seed 5, frame 000023 had ``Car … 425.00 178.00 445.00 178.00`` (zero height)."""
    from monojsg.synth.generate import synth_frame

    frame = synth_frame(23, 5)
    b = frame.labels.box2d
    assert len(b) > 0
    assert np.all(b[:, 2] > b[:, 0]) and np.all(b[:, 3] > b[:, 1]), b
