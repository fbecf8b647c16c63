"""Why the loader's buffer-shuffle key ends in ``_BUFFER_SALT`` (issue 16, point 9)."""

from __future__ import annotations

import numpy as np
from monojsg.datasets import stream


def test_buffer_salt_separates_the_buffer_stream_from_the_permutation_stream():
    seed, epoch = 7, 3
    draw = lambda g: g.integers(1 << 62, size=4).tolist()  # noqa: E731
    # SeedSequence ignores trailing zero words: without the salt, rank 0's first logical pass would
    # reuse the row-group permutation's generator (seed, epoch)
    assert draw(stream._rng(seed, epoch, 0, 0)) == draw(stream._rng(seed, epoch))
    assert stream._BUFFER_SALT & 0xFFFFFFFF != 0
    assert draw(stream._rng(seed, epoch, 0, 0, stream._BUFFER_SALT)) != draw(stream._rng(seed, epoch))
    np.testing.assert_array_equal(stream.row_group_order(10, seed, epoch, True),
                                  stream._rng(seed, epoch).permutation(10))
