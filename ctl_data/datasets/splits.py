"""Train / val / test assignment of one environment's samples (``dataset.*``).

- ``random`` (the paper's): a seeded permutation of the samples, cut at the fractions.
- ``block`` (default): each bag's time line is cut into blocks of ``block_seconds`` (from the
  bag's first sample); the blocks of all the environment's bags are shuffled (seeded) and dealt
  to the splits until each holds its fraction of the samples. Near-identical neighbouring samples
  then share a split; at a boundary between blocks of different splits, samples whose state is
  within ``guard_seconds`` of it are dropped (``split_guard``), and so are samples whose snapshot
  was taken in a block of another split (``split_snapshot``: no snapshot feeds two splits).

The seed is ``(dataset.seed, crc32(environment name))``; with the samples sorted by (bag, stamp,
snapshot stamp) first, the same inputs give the same splits whatever the environment order.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from ctl_data.config import DatasetConfig
from ctl_data.layout import SPLITS

NS = 1_000_000_000


@dataclass
class SplitResult:
    """Per sample: split index (0 train, 1 val, 2 test) or -1 (dropped); and the counts."""

    split: np.ndarray
    drops: dict[str, int] = field(default_factory=dict)
    blocks: dict[str, int] = field(default_factory=dict)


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


def assign_splits(bag: np.ndarray, stamp: np.ndarray, snapshot_stamp: np.ndarray,
                  cfg: DatasetConfig, env: str) -> SplitResult:
    if cfg.split == "random":
        return random_split(len(stamp), cfg, env)
    return block_split(bag, stamp, snapshot_stamp, cfg, env)
