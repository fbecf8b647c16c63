"""The epoch plan: canonical partitions of row groups, their global sequence, and how processes own them.

Everything here is a pure function of integers — no files, no torch — so that every process
(main, every worker of every rank) derives the same plan on its own.

**Canonical partitions.** An epoch deals the manifest's row groups (``rg_shard[g]``, ``rg_rows[g]``)
to ``C`` *partitions* (the canonical partition count, fixed when a run starts and kept in its loader
state), whole row groups only (:func:`epoch_plan`):

1. the row groups are permuted with ``rng(seed, epoch)``;
2. the ``C`` partitions are *lanes* that run side by side, each holding one row group at a time:
   when a lane finishes its row group it takes the next one of the permutation whose shard is not
   open in another lane (the first one otherwise), so the ``C`` open row groups come from ``C``
   different shards where the dataset has that many, and every lane ends within one row group of
   the others (balanced partitions);
3. a lane emits one row per time unit, its rows in a random order, and the lanes are merged by time
   with a random jitter inside each unit: the **global sequence**, a pure function of
   ``(seed, epoch, manifest, C)``; every ``C`` consecutive positions hold about one row of each
   open row group;
4. optionally a block shuffle permutes the positions inside consecutive blocks of ``B``
   (``shuffle_buffer``).

A partition's *stream* is the global sequence restricted to its rows. Without shuffle the sequence
is the manifest order and partition ``c`` holds the ``c``-th of ``C`` consecutive, equally large runs
of row groups. With fewer row groups than partitions, row groups are cut into runs of rows first so
that no partition is empty (then a row group can be read by more than one process).

**Ownership** (:class:`Topology`): the ``P = W·n`` processes (``W`` ranks × ``n`` workers; process
``p = r·n + w``) must divide ``C``; process ``p`` owns the partitions ``c ≡ p (mod P)`` and delivers
the global sequence restricted to them, in order. So each row group is read and decoded by exactly
one process per epoch, and a process holds about ``C / P`` row groups at once (one per partition it
owns): the trade-off between mixing within a batch (a batch comes from one process) and memory
per process. Worker ``w`` of a rank cuts its samples into batches of ``b``; the ``DataLoader``
yields them round-robin over the workers (worker ``w``'s ``k``-th batch in slot ``(k, w)``, a
worker that has run out skipped). With ``equal_ranks`` every rank yields the same number of
batches (the smallest rank's count: DDP lockstep; the others' last batches are left out).

**Resume** (:func:`consumed`): what a run has consumed is, for every partition, a prefix of its
stream: the state is the vector ``offsets[C]`` of consumed counts (its sum is the global number of
samples consumed). It is derived from the number of batches every rank has consumed (DDP: the same
on every rank) and resumes on any topology whose ``P`` divides ``C``: each process continues its
partitions' streams after their offsets — no sample skipped or repeated. One number cannot do it:
mid-cycle, the ``n`` workers of a rank have delivered different numbers of batches.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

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

#: Largest canonical partition count (the loader keeps the resume offsets in a fixed shared block).
MAX_PARTITIONS = 4096


def rng(*key: int) -> np.random.Generator:
    """The generator of a key of integers (``seed, epoch, …``), stable across numpy versions' seeding."""
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])


def row_group_order(num_row_groups: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The epoch's row-group permutation ``[G]`` (``range(G)`` without shuffle)."""
    if not shuffle:
        return np.arange(num_row_groups, dtype=np.int64)
    return rng(seed, epoch, _RG_SALT).permutation(num_row_groups).astype(np.int64)


def deal_lanes(order: np.ndarray, rg_shard: np.ndarray, rg_rows: np.ndarray, lanes: int) -> tuple[np.ndarray, np.ndarray]:
    """Start time ``[G]`` (in rows) and lane ``[G]`` of every row group when ``lanes`` lanes consume ``order``.

    The lane that frees up first (lowest index on ties) takes the next row group of ``order``
    whose shard is open in no other lane; when every candidate's shard is open it takes the next
    one. Both arrays are indexed by row group.
    """
    G = len(order)
    start = np.zeros(G, np.int64)
    lane_of = np.zeros(G, np.int64)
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
        lane_of[order[pick]] = lane
        heapq.heappush(heap, (t + rows[pick], lane))
    return start, lane_of


def split_units(rg_rows: np.ndarray, partitions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The units dealt to partitions: ``(unit_rg, unit_first_row, unit_rows)``, each ``[U]``.

    Whole row groups when there are at least ``partitions`` of them; otherwise every row group is
    cut into ``⌈partitions / G⌉`` runs of consecutive rows (as equal as possible, none empty).
    """
    rows = np.asarray(rg_rows, np.int64)
    G = len(rows)
    if G >= partitions or G == 0:
        return np.arange(G, dtype=np.int64), np.zeros(G, np.int64), rows.copy()
    k = -(-int(partitions) // G)
    parts = np.minimum(rows, k)  # runs per row group
    unit_rg = np.repeat(np.arange(G, dtype=np.int64), parts)
    j = np.arange(len(unit_rg)) - np.repeat(np.cumsum(parts) - parts, parts)  # run index within its row group
    n = np.repeat(rows, parts)
    m = np.repeat(parts, parts)
    lo = (j * n) // m
    hi = ((j + 1) * n) // m
    return unit_rg, lo.astype(np.int64), (hi - lo).astype(np.int64)


def consecutive_runs(unit_rows: np.ndarray, partitions: int) -> np.ndarray:
    """Partition ``[U]`` of every unit when ``partitions`` consecutive runs of units share the rows about
    equally (none empty while there are units left for it)."""
    rows = np.asarray(unit_rows, np.int64).tolist()
    U, C, N = len(rows), int(partitions), float(sum(rows))
    part = np.zeros(U, np.int64)
    c, acc = 0, 0
    for u, n in enumerate(rows):
        part[u] = c
        acc += n
        if c < C - 1 and (acc >= (c + 1) * N / C or U - u - 1 <= C - c - 1):
            c += 1
    return part


@dataclass(frozen=True)
class EpochPlan:
    """One epoch's global sequence and its partitions (all ``[N]`` arrays are indexed by position).

    Attributes:
        sequence: flat frame index (manifest order: row groups end to end) at each position.
        partition: the partition of the frame at each position.
        index: the frame's index in its partition's stream.
        sizes: ``[C]`` frames per partition.
    """

    sequence: np.ndarray
    partition: np.ndarray
    index: np.ndarray
    sizes: np.ndarray

    @property
    def partitions(self) -> int:
        return len(self.sizes)

    @property
    def num_frames(self) -> int:
        return len(self.sequence)


def _index_in_partition(partition: np.ndarray, C: int) -> tuple[np.ndarray, np.ndarray]:
    sizes = np.bincount(partition, minlength=C).astype(np.int64)
    order = np.argsort(partition, kind="stable")
    index = np.empty(len(partition), np.int64)
    index[order] = np.arange(len(partition), dtype=np.int64) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    return index, sizes


def epoch_plan(
    rg_shard: np.ndarray,
    rg_rows: np.ndarray,
    seed: int,
    epoch: int,
    shuffle: bool,
    partitions: int,
    block: int = 0,
) -> EpochPlan:
    """The epoch's :class:`EpochPlan`: a pure function of ``(seed, epoch, manifest, C)`` (module docstring).

    Args:
        rg_shard, rg_rows: ``[G]`` shard index and row count of every row group, in manifest order.
        seed, epoch: the key of every random choice.
        shuffle: without it, the manifest order (partitions: consecutive runs of row groups).
        partitions: ``C``, the canonical partition count.
        block: ``B``, block-shuffle size in positions (``shuffle_buffer``; ≤ 1: none).
    """
    C = int(partitions)
    if not 1 <= C <= MAX_PARTITIONS:
        raise ValueError(f"canonical partition count {C} is not in [1, {MAX_PARTITIONS}]")
    rg_rows = np.asarray(rg_rows, np.int64)
    rg_shard = np.asarray(rg_shard, np.int64)
    N = int(rg_rows.sum())
    rg_first = np.concatenate([[0], np.cumsum(rg_rows)[:-1]]).astype(np.int64)
    unit_rg, unit_lo, unit_rows = split_units(rg_rows, C)
    unit_first = rg_first[unit_rg] + unit_lo  # flat index of each unit's first frame
    U = len(unit_rows)
    u_of = np.repeat(np.arange(U, dtype=np.int64), unit_rows)  # unit of every flat frame
    if not shuffle or N == 0:
        seq = np.arange(N, dtype=np.int64)
        unit_part = consecutive_runs(unit_rows, C)
        part = unit_part[u_of]
    else:
        order = row_group_order(U, seed, epoch, True)
        start, unit_part = deal_lanes(order, rg_shard[unit_rg], unit_rows, C)
        r = rng(seed, epoch, _ROW_SALT)
        key = r.random(N)
        by_unit = np.lexsort((key, u_of))  # frames grouped by unit, randomly ordered inside
        rank_in_unit = np.empty(N, np.int64)
        rank_in_unit[by_unit] = np.arange(N, dtype=np.int64) - np.repeat(unit_first, unit_rows)  # units tile 0..N
        time = (start[u_of] + rank_in_unit).astype(np.float64) + r.random(N)
        seq = np.argsort(time, kind="stable").astype(np.int64)
        if block > 1:
            b = rng(seed, epoch, _BLOCK_SALT)
            seq = seq[np.lexsort((b.random(N), np.arange(N) // int(block)))]
        part = unit_part[u_of[seq]]
    index, sizes = _index_in_partition(part, C)
    return EpochPlan(seq, part, index, sizes)


# --- ownership, batches, resume ---------------------------------------------------------------------


@dataclass(frozen=True)
class Topology:
    """Who reads: ``world_size`` ranks × ``num_workers`` workers (0: in the main process), ``batch_size``
    samples per batch, ``drop_last`` (each worker's partial last batch), ``equal_ranks`` (DDP lockstep)."""

    world_size: int = 1
    num_workers: int = 0
    batch_size: int = 1
    drop_last: bool = False
    equal_ranks: bool = False

    @property
    def workers(self) -> int:
        """Processes per rank that read (a rank without worker processes reads in its main process)."""
        return max(1, int(self.num_workers))

    @property
    def processes(self) -> int:
        return int(self.world_size) * self.workers

    def process(self, rank: int, worker: int) -> int:
        return int(rank) * self.workers + int(worker)

    def check(self, partitions: int) -> None:
        """Raise ``ValueError`` unless ``P = world_size × workers`` divides ``partitions``."""
        P = self.processes
        if partitions % P:
            raise ValueError(
                f"{self.world_size} rank(s) x {self.workers} worker(s) = {P} reading processes do not divide the "
                f"canonical partition count {partitions}: every process must own whole partitions so that each "
                f"row group is read by one process (choose a topology whose process count divides {partitions}, or "
                "start the run with a matching stream.canonical_partitions)")  # fmt: skip


def zero_offsets(plan: EpochPlan) -> np.ndarray:
    return np.zeros(plan.partitions, np.int64)


def process_positions(plan: EpochPlan, offsets: np.ndarray, process: int, processes: int) -> np.ndarray:
    """The positions process ``process`` of ``processes`` delivers after ``offsets``, in order."""
    off = np.asarray(offsets, np.int64)
    mine = (plan.partition % int(processes) == int(process)) & (plan.index >= off[plan.partition])
    return np.flatnonzero(mine)


def process_counts(plan: EpochPlan, offsets: np.ndarray, processes: int) -> np.ndarray:
    """``[P]`` samples each process has left after ``offsets``."""
    left = plan.sizes - np.asarray(offsets, np.int64)
    return np.bincount(np.arange(plan.partitions) % int(processes), weights=left, minlength=int(processes)).astype(np.int64)


def rank_schedule(plan: EpochPlan, offsets: np.ndarray, topo: Topology, rank: int) -> np.ndarray:
    """``[J, 3]`` batches of rank ``rank`` in the order its ``DataLoader`` yields them: ``(worker, lo, hi)``,
    a range of that worker's samples (:func:`process_positions`)."""
    topo.check(plan.partitions)
    n, b = topo.workers, int(topo.batch_size)
    counts = process_counts(plan, offsets, topo.processes).reshape(topo.world_size, n)
    nb = counts // b + ((counts % b > 0) & (not topo.drop_last))  # batches per worker
    J = nb.sum(axis=1)
    keep = int(J.min()) if topo.equal_ranks else int(J[rank])
    mine = nb[rank]
    w = np.repeat(np.arange(n, dtype=np.int64), mine)
    k = np.arange(int(mine.sum()), dtype=np.int64) - np.repeat(np.cumsum(mine) - mine, mine)
    order = np.lexsort((w, k))[:keep]  # slot (k, w): round-robin over the workers that still have batches
    w, k = w[order], k[order]
    lo = k * b
    hi = np.minimum(lo + b, counts[rank][w])
    return np.stack([w, lo, hi], axis=1) if len(w) else np.zeros((0, 3), np.int64)


def worker_positions(plan: EpochPlan, offsets: np.ndarray, topo: Topology, rank: int, worker: int) -> np.ndarray:
    """The positions worker ``worker`` of rank ``rank`` delivers (its batches of :func:`rank_schedule`)."""
    sched = rank_schedule(plan, offsets, topo, rank)
    mine = sched[sched[:, 0] == worker]
    q = int(mine[:, 2].max()) if len(mine) else 0
    return process_positions(plan, offsets, topo.process(rank, worker), topo.processes)[:q]


def rank_batch_count(plan: EpochPlan, offsets: np.ndarray, topo: Topology, rank: int) -> int:
    return len(rank_schedule(plan, offsets, topo, rank))


def consumed(plan: EpochPlan, offsets: np.ndarray, topo: Topology, batches: int) -> np.ndarray:
    """The offsets ``[C]`` once every rank has consumed ``batches`` batches after ``offsets``.

    Every rank consumes the same number of batches (DDP), so one count gives the position of all.
    Once every rank has consumed all its batches the epoch is over: every partition is consumed
    (including what ``equal_ranks`` / ``drop_last`` leave out of the epoch).
    """
    off = np.asarray(offsets, np.int64).copy()
    P = topo.processes
    done = True
    for r in range(topo.world_size):
        sched = rank_schedule(plan, offsets, topo, r)
        done &= batches >= len(sched)
        used = sched[: max(0, int(batches))]
        for w in range(topo.workers):
            q = used[used[:, 0] == w]
            if not len(q):
                continue
            pos = process_positions(plan, offsets, topo.process(r, w), P)[: int(q[:, 2].max())]
            off += np.bincount(plan.partition[pos], minlength=plan.partitions)
    return plan.sizes.copy() if done else off


# --- figures of a plan ----------------------------------------------------------------------------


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
