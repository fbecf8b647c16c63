"""The epoch plan: a topology-free global sample sequence and how ranks and workers split it.

Everything here is a pure function of integers — no files, no torch — so that every process
(main, every worker of every rank) derives the same plan on its own.

**The global sequence** of an epoch is a pure function of ``(seed, epoch)`` and the manifest's row
groups (``rg_shard[g]``, ``rg_rows[g]``); it does not depend on the number of ranks, workers or the
batch size (:func:`epoch_sequence`):

1. the row groups are permuted with ``rng(seed, epoch)``;
2. they are dealt to ``M`` *lanes* (``shuffle_row_groups``) that run side by side, each holding
   one row group at a time: when a lane finishes its row group it takes the next one of the
   permutation whose shard is not open in another lane (the first one otherwise), so the ``M``
   open row groups come from ``M`` different shards where the dataset has that many;
3. a lane emits one row per time unit, its rows in a random order, and the lanes are merged by
   time with a random jitter inside each unit: every ``M`` consecutive positions hold about one
   row of each open row group, in a random order;
4. a block shuffle permutes the positions inside consecutive blocks of ``B`` (``shuffle_buffer``).

So the mixing is part of the global sequence (the same for any topology); at any position at most
``M`` row groups are open, and a row is emitted at most ``B`` positions from its lane time.

**The split** (:func:`rank_batches`): the sequence is consumed in *steps* of ``W·b`` positions
(``W`` ranks, ``b`` samples per rank batch); in step ``s`` rank ``r`` takes positions
``[s·W·b + r·b, s·W·b + (r+1)·b)``, worker ``w`` of ``n`` the rank's batches ``j ≡ w (mod n)``
(what a ``DataLoader`` over an ``IterableDataset`` collects round-robin, so the batches reach the
training loop in step order). The tail (fewer than ``W·b`` positions) is split in ``W`` parts, all
of ``⌊R/W⌋`` with ``equal_ranks`` (DDP lockstep: the ``R mod W`` last positions are skipped).
A resume from global position ``k`` applies the same rule to the positions after ``k``, with any
``(W, b, n)``.
"""

from __future__ import annotations

import heapq

import numpy as np

#: Last words of the keys of an epoch's plan streams, ``rng(seed, epoch, salt)``. They must be
#: non-zero: ``SeedSequence`` ignores trailing zero words (``[s, e, 0]`` seeds exactly like
#: ``[s, e]``), and must not be a frame index, since augmentation draws from ``rng(seed, epoch,
#: frame)`` (a frame index reaches them only beyond 6·10⁸ frames). The values are arbitrary
#: recognisable 32-bit words (golden-ratio, xorshift and fast-inverse-square-root constants); changing
#: one changes every shuffle order (``tests/test_loader_seeds.py`` checks the separation).
_RG_SALT = 0x9E3779B9
_ROW_SALT = 0x2545F491
_BLOCK_SALT = 0x5F3759DF


def rng(*key: int) -> np.random.Generator:
    """The generator of a key of integers (``seed, epoch, …``), stable across numpy versions' seeding."""
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])


def row_group_order(num_row_groups: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The epoch's row-group permutation ``[G]`` (``range(G)`` without shuffle)."""
    if not shuffle:
        return np.arange(num_row_groups, dtype=np.int64)
    return rng(seed, epoch, _RG_SALT).permutation(num_row_groups).astype(np.int64)


def deal_lanes(order: np.ndarray, rg_shard: np.ndarray, rg_rows: np.ndarray, lanes: int) -> np.ndarray:
    """Start time ``[G]`` (in rows) of every row group when ``lanes`` lanes consume ``order``.

    The lane that frees up first (lowest index on ties) takes the next row group of ``order``
    whose shard is open in no other lane; when every candidate's shard is open it takes the next
    one. Returns ``start[g]`` indexed by row group.
    """
    G = len(order)
    start = np.zeros(G, np.int64)
    lanes = max(1, min(int(lanes), G))
    used = np.zeros(G, bool)
    open_count: dict[int, int] = {}
    lane_shard = [-1] * lanes
    heap = [(0, lane) for lane in range(lanes)]
    head = 0
    shard = rg_shard[order].tolist()
    rows = rg_rows[order].tolist()
    for _ in range(G):
        t, lane = heapq.heappop(heap)
        prev = lane_shard[lane]
        if prev >= 0:
            open_count[prev] -= 1
        while used[head]:
            head += 1
        pick = head
        i, scanned = head, 0
        while i < G and scanned <= lanes:  # the open shards block at most `lanes - 1` candidates in a row
            if not used[i]:
                if open_count.get(shard[i], 0) == 0:
                    pick = i
                    break
                scanned += 1
            i += 1
        used[pick] = True
        s = shard[pick]
        open_count[s] = open_count.get(s, 0) + 1
        lane_shard[lane] = s
        start[order[pick]] = t
        heapq.heappush(heap, (t + rows[pick], lane))
    return start


def epoch_sequence(
    rg_shard: np.ndarray,
    rg_rows: np.ndarray,
    seed: int,
    epoch: int,
    shuffle: bool,
    lanes: int,
    block: int,
) -> np.ndarray:
    """The epoch's global sequence ``[N]`` of flat frame indices (manifest order: row groups end to end).

    Args:
        rg_shard, rg_rows: ``[G]`` shard index and row count of every row group, in manifest order.
        seed, epoch: the key of every random choice.
        shuffle: without it, the manifest order.
        lanes: ``M``, row groups open side by side (``shuffle_row_groups``).
        block: ``B``, block-shuffle size in positions (``shuffle_buffer``; ≤ 1: none).
    """
    rg_rows = np.asarray(rg_rows, np.int64)
    N = int(rg_rows.sum())
    if not shuffle or N == 0:
        return np.arange(N, dtype=np.int64)
    G = len(rg_rows)
    first = np.concatenate([[0], np.cumsum(rg_rows)[:-1]]).astype(np.int64)
    order = row_group_order(G, seed, epoch, True)
    start = deal_lanes(order, np.asarray(rg_shard, np.int64), rg_rows, lanes)
    g = np.repeat(np.arange(G, dtype=np.int64), rg_rows)  # row group of every flat frame
    r = rng(seed, epoch, _ROW_SALT)
    key = r.random(N)
    by_rg = np.lexsort((key, g))  # frames grouped by row group, randomly ordered inside
    rank_in_rg = np.empty(N, np.int64)
    rank_in_rg[by_rg] = np.arange(N, dtype=np.int64) - np.repeat(first, rg_rows)
    time = (start[g] + rank_in_rg).astype(np.float64) + r.random(N)
    seq = np.argsort(time, kind="stable").astype(np.int64)
    if block > 1:
        b = rng(seed, epoch, _BLOCK_SALT)
        seq = seq[np.lexsort((b.random(N), np.arange(N) // int(block)))]
    return seq


def rank_batches(
    total: int,
    start: int,
    rank: int,
    world_size: int,
    batch_size: int,
    equal_ranks: bool,
    drop_last: bool,
) -> np.ndarray:
    """``[J, 2]`` position ranges ``[lo, hi)`` of the batches rank ``rank`` takes after position ``start``."""
    W, b = int(world_size), int(batch_size)
    rest = max(0, int(total) - int(start))
    steps = rest // (W * b)
    lo = int(start) + np.arange(steps, dtype=np.int64) * W * b + rank * b
    out = [np.stack([lo, lo + b], axis=1)] if steps else []
    R = rest - steps * W * b
    if R > 0:
        t0 = int(start) + steps * W * b
        if equal_ranks:
            per = R // W
            a, z = t0 + rank * per, t0 + (rank + 1) * per
        else:
            a, z = t0 + rank * R // W, t0 + (rank + 1) * R // W
        if z > a and not (drop_last and z - a < b):
            out.append(np.asarray([[a, z]], np.int64))
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), np.int64)


def position_after(total: int, start: int, world_size: int, batch_size: int, consumed: int) -> int:
    """The global position once every rank has consumed ``consumed`` batches after ``start``.

    Every rank consumes the same number of batches per step (DDP), so one count gives the
    position of all. After the tail step the position is ``total`` (the epoch is over).
    """
    step = int(world_size) * int(batch_size)
    full = max(0, int(total) - int(start)) // step
    if consumed <= full:
        return int(start) + int(consumed) * step
    return int(total)


def worker_batches(batches: np.ndarray, worker: int, num_workers: int) -> np.ndarray:
    """The rank batches of worker ``worker``: ``j ≡ worker (mod num_workers)``."""
    return batches[int(worker) :: max(1, int(num_workers))]


def positions(batches: np.ndarray) -> np.ndarray:
    """The positions ``[P]`` of ``batches`` (``[J, 2]`` ranges), in order."""
    if len(batches) == 0:
        return np.zeros(0, np.int64)
    sizes = batches[:, 1] - batches[:, 0]
    base = np.repeat(batches[:, 0] - np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes)
    return base + np.arange(int(sizes.sum()), dtype=np.int64)


def distinct_per_batch(groups: np.ndarray, batch_size: int) -> float:
    """Mean number of distinct values of ``groups`` (e.g. the shard of each emitted frame) per batch."""
    n = len(groups) // batch_size
    if n == 0:
        return 0.0
    g = np.sort(np.asarray(groups[: n * batch_size]).reshape(n, batch_size), axis=1)
    return float(np.mean(1 + (np.diff(g, axis=1) != 0).sum(axis=1)))


def rank_correlation(emitted: np.ndarray) -> float:
    """Spearman rank correlation between emission order and storage order (``emitted``: flat indices)."""
    x = np.asarray(emitted)
    if len(x) < 2:
        return 0.0
    ranks = np.empty(len(x), np.float64)
    ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
    return float(np.corrcoef(np.arange(len(x), dtype=np.float64), ranks)[0, 1])


def max_open(groups: np.ndarray) -> int:
    """Most groups (e.g. row groups) held at once by a reader of ``groups`` in this order, if it
    holds each from its first to its last occurrence: the memory bound of a worker, in row groups."""
    g = np.asarray(groups, np.int64)
    if len(g) == 0:
        return 0
    uniq, first = np.unique(g, return_index=True)
    last = len(g) - 1 - np.unique(g[::-1], return_index=True)[1]
    ev = np.zeros(len(g) + 1, np.int64)
    np.add.at(ev, first, 1)
    np.add.at(ev, last + 1, -1)
    return int(np.cumsum(ev).max())
