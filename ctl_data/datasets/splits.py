"""Train / val / test assignment of one environment's samples (``dataset.*``).

- ``block`` (default): each bag's time line is cut into blocks of ``block_seconds`` (from the
  bag's first sample); the blocks of all the environment's bags are shuffled (seeded) and dealt
  to the splits until each holds its fraction of the samples. Near-identical neighbouring samples
  then share a split; at a boundary between blocks of different splits, samples whose state is
  within ``guard_seconds`` of it are dropped (``split_guard``), and so are samples whose snapshot
  was taken in a block of another split (``split_snapshot``: no snapshot feeds two splits).
- ``state``: the states (bag, stamp) are shuffled and dealt to the splits by their rows; every
  row of a state is on one side, but neighbouring states (the same place a tenth of a second
  later) are not: the weakest held-out split.
- ``bag``: whole bags (drives) are shuffled and dealt to the splits by count (largest remainder
  of ``fractions`` x bags), every split of a positive fraction getting at least one bag: "does it
  work on the next drive?". An environment with fewer bags than such splits is refused (a split
  would be empty or would have to cut a drive, which ``block`` does).
- ``random`` (the paper's and its released code's): a seeded permutation of the rows, cut at the
  fractions. Rows of one state (and its neighbours) land in train and in val/test: its val and
  test numbers are in-sample, and the card, the build log and the training report say so.

The seed is ``(dataset.seed, crc32(environment name))``; with the samples sorted by (bag, stamp,
snapshot stamp) first, the same inputs give the same splits whatever the environment order.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from ctl_data.config import DatasetConfig
from ctl_data.errors import DatasetError
from ctl_data.layout import SPLITS

NS = 1_000_000_000


@dataclass
class SplitResult:
    """Per sample: split index (0 train, 1 val, 2 test) or -1 (dropped); and the counts."""

    split: np.ndarray
    drops: dict[str, int] = field(default_factory=dict)
    blocks: dict[str, int] = field(default_factory=dict)
    bags: dict[str, list[str]] = field(default_factory=dict)  # bag mode: the bags of each split


def env_rng(cfg: DatasetConfig, env: str) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, zlib.crc32(env.encode())])


def _cut(sizes: np.ndarray, fractions: tuple[float, float, float]) -> np.ndarray:
    """Split of each item (in the given order) by the midpoint of its cumulative share."""
    total = sizes.sum()
    mid = (np.cumsum(sizes) - sizes / 2.0) / max(total, 1)
    bounds = np.cumsum(fractions)[:2]
    return np.searchsorted(bounds, mid, side="right").astype(np.int64)


def random_split(n: int, cfg: DatasetConfig, env: str) -> SplitResult:
    perm = env_rng(cfg, env).permutation(n)
    split = np.empty(n, dtype=np.int64)
    split[perm] = _cut(np.ones(n), cfg.fractions)
    return SplitResult(split, {})


def block_split(bag: np.ndarray, stamp: np.ndarray, snapshot_stamp: np.ndarray,
                cfg: DatasetConfig, env: str) -> SplitResult:
    """``bag``: integer bag index per sample; stamps int64 ns."""
    block_ns = int(round(cfg.block_seconds * NS))
    guard_ns = int(round(cfg.guard_seconds * NS))
    n = len(stamp)
    t0 = np.zeros(int(bag.max()) + 1 if n else 0, dtype=np.int64)
    for b in np.unique(bag):
        t0[b] = stamp[bag == b].min()
    blk = (stamp - t0[bag]) // block_ns
    # blocks as (bag, block) keys, in sorted order: independent of sample order
    keys, inverse, sizes = np.unique(np.stack([bag, blk], axis=1), axis=0, return_inverse=True,
                                     return_counts=True)
    inverse = inverse.reshape(-1)
    order = env_rng(cfg, env).permutation(len(keys))
    block_split_ = np.empty(len(keys), dtype=np.int64)
    block_split_[order] = _cut(sizes[order], cfg.fractions)
    # a split with a positive fraction gets at least one block when there are enough blocks
    for s in range(3):
        if cfg.fractions[s] > 0 and not (block_split_ == s).any():
            counts = np.bincount(block_split_, minlength=3)
            donor = int(np.argmax(counts))
            if counts[donor] > 1:
                cand = np.flatnonzero(block_split_ == donor)
                block_split_[cand[np.argmin(sizes[cand])]] = s
    split = block_split_[inverse]

    def split_of(bags: np.ndarray, blocks: np.ndarray) -> np.ndarray:
        """Split of (bag, block) keys; -1 where that block has no samples."""
        idx = np.searchsorted(keys[:, 0] * (1 << 32) + keys[:, 1], bags * (1 << 32) + blocks)
        idx = np.minimum(idx, len(keys) - 1)
        hit = (keys[idx, 0] == bags) & (keys[idx, 1] == blocks)
        return np.where(hit, block_split_[idx], -1)

    start = t0[bag] + blk * block_ns
    prev = split_of(bag, blk - 1)
    nxt = split_of(bag, blk + 1)
    near = ((stamp - start < guard_ns) & (prev >= 0) & (prev != split)) | \
           ((start + block_ns - stamp <= guard_ns) & (nxt >= 0) & (nxt != split))
    snap_blk = np.floor_divide(snapshot_stamp - t0[bag], block_ns)
    snap_split = split_of(bag, snap_blk)
    cross = ~near & (snap_split >= 0) & (snap_split != split)
    out = np.where(near | cross, -1, split)
    blocks = {SPLITS[s]: int((block_split_ == s).sum()) for s in range(3)}
    return SplitResult(out, {"split_guard": int(near.sum()), "split_snapshot": int(cross.sum())},
                       blocks)


def state_split(bag: np.ndarray, stamp: np.ndarray, cfg: DatasetConfig, env: str
                ) -> SplitResult:
    """Deal the states (bag, stamp), shuffled, to the splits by their rows."""
    if len(stamp) == 0:
        return SplitResult(np.zeros(0, np.int64), {})
    keys, inverse, sizes = np.unique(np.stack([bag, stamp], axis=1), axis=0,
                                     return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    order = env_rng(cfg, env).permutation(len(keys))
    of_state = np.empty(len(keys), dtype=np.int64)
    of_state[order] = _cut(sizes[order], cfg.fractions)
    return SplitResult(of_state[inverse], {})


def bag_counts(n: int, fractions: tuple[float, float, float]) -> np.ndarray:
    """How many of ``n`` bags each split gets: the largest remainder of ``fractions`` x ``n``,
    then one for every split of a positive fraction that got none, taken from the split holding
    the most (``n`` must be at least the number of such splits)."""
    want = np.asarray(fractions, dtype=np.float64) * n
    counts = np.floor(want).astype(np.int64)
    rest = n - int(counts.sum())
    for s in np.argsort(-(want - counts), kind="stable")[:rest]:
        counts[s] += 1
    for s in range(3):
        if fractions[s] > 0 and counts[s] == 0:
            counts[int(np.argmax(counts))] -= 1
            counts[s] = 1
    return counts


def bag_split(bag: np.ndarray, bag_names: list[str], cfg: DatasetConfig, env: str
              ) -> SplitResult:
    """Deal whole bags, shuffled, to the splits by count (:func:`bag_counts`).

    Raises:
        DatasetError: ``env`` has fewer bags than splits of a positive fraction.
    """
    need = sum(1 for f in cfg.fractions if f > 0)
    n = len(bag_names)
    if n < need:
        named = ", ".join(s for s, f in zip(SPLITS, cfg.fractions, strict=True) if f > 0)
        raise DatasetError(
            f"environment {env}: dataset.split=bag deals whole bags to {named} (one at least "
            f"each), but it has {n} bag(s) ({', '.join(bag_names)}); give {need} or more drives "
            "of it, use dataset.split=block (time blocks within the drives), or set a fraction "
            "to 0 in dataset.fractions")
    order = env_rng(cfg, env).permutation(n)
    of_bag = np.empty(n, dtype=np.int64)
    of_bag[order] = np.repeat(np.arange(3), bag_counts(n, cfg.fractions))
    blocks = {SPLITS[s]: int((of_bag == s).sum()) for s in range(3)}
    dealt = {SPLITS[s]: [bag_names[i] for i in np.flatnonzero(of_bag == s)] for s in range(3)}
    return SplitResult(of_bag[bag], {}, blocks, dealt)


def assign_splits(bag: np.ndarray, stamp: np.ndarray, snapshot_stamp: np.ndarray,
                  cfg: DatasetConfig, env: str, bag_names: list[str] | None = None
                  ) -> SplitResult:
    """The split of each sample by ``cfg.split``; ``bag`` indexes ``bag_names`` (sorted).

    Raises:
        DatasetError: ``bag`` mode with too few bags (:func:`bag_split`).
    """
    if cfg.split == "random":
        return random_split(len(stamp), cfg, env)
    if cfg.split == "state":
        return state_split(bag, stamp, cfg, env)
    if cfg.split == "bag":
        names = bag_names if bag_names is not None else \
            [str(b) for b in range(int(bag.max()) + 1 if len(bag) else 0)]
        return bag_split(bag, names, cfg, env)
    return block_split(bag, stamp, snapshot_stamp, cfg, env)
