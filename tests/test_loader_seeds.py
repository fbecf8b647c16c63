"""Why the plan's generator keys end in non-zero salts (issue 16, point 9; issue 17's plan)."""

from __future__ import annotations

import numpy as np
from monojsg.datasets import plan


def test_salts_separate_the_plan_streams_from_augmentation():
    seed, epoch = 7, 3
    draw = lambda g: g.integers(1 << 62, size=4).tolist()  # noqa: E731
    # SeedSequence ignores trailing zero words: a zero salt would make a plan stream the generator
    # of (seed, epoch) — the augmentation stream of frame 0, rng(seed, epoch, 0)
    assert draw(plan.rng(seed, epoch, 0)) == draw(plan.rng(seed, epoch))
    salts = (plan._RG_SALT, plan._ROW_SALT, plan._BLOCK_SALT)
    assert len(set(salts)) == 3 and all(s & 0xFFFFFFFF != 0 and s > 5 * 10**8 for s in salts)
    augment = {tuple(draw(plan.rng(seed, epoch, f))) for f in range(64)}
    assert not augment & {tuple(draw(plan.rng(seed, epoch, s))) for s in salts}
    np.testing.assert_array_equal(plan.row_group_order(10, seed, epoch, True),
                                  plan.rng(seed, epoch, plan._RG_SALT).permutation(10))
