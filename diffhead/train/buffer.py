"""A fixed-capacity replay buffer of transitions, uniform sampling, numpy storage."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer of named arrays; `sample` draws uniformly among the filled slots only.

    Args:
        capacity: slots; once full, the oldest transitions are overwritten.
        specs: name -> (per-item shape, numpy dtype), e.g. {"current": ((1, 4, 2), "float32")}.
        seed: seeds the sampling generator (`sample` is reproducible, also across `save/load`).
    """

    def __init__(self, capacity: int, specs: dict[str, tuple[tuple[int, ...], str]],
                 seed: int = 0) -> None:  # fmt: skip
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if not specs:
            raise ValueError("specs must name at least one array")
        self.capacity = int(capacity)
        self.specs = {k: (tuple(int(n) for n in shape), np.dtype(dtype).name)
                      for k, (shape, dtype) in specs.items()}  # fmt: skip
        self.data = {k: np.zeros((self.capacity, *s), dtype=d) for k, (s, d) in self.specs.items()}
        self.rng = np.random.default_rng(seed)
        self.size = 0  # filled slots
        self.cursor = 0  # next slot to write
        self.added = 0  # transitions ever added

    def __len__(self) -> int:
        return self.size

    def add(self, items: dict[str, np.ndarray]) -> None:
        """Append a batch: every spec'd name -> array (n, *shape); n may exceed capacity."""
        missing = set(self.specs) - set(items)
        if missing:
            raise KeyError(f"add() is missing {sorted(missing)}; the buffer holds "
                           f"{sorted(self.specs)}")  # fmt: skip
        n = None
        for k, (shape, _) in self.specs.items():
            a = np.asarray(items[k])
            if a.shape[1:] != shape or (n is not None and a.shape[0] != n):
                raise ValueError(f"{k} must be (n, {', '.join(map(str, shape))}), got {a.shape}")
            n = a.shape[0]
        if n == 0:
            return
        idx = (self.cursor + np.arange(n)) % self.capacity
        keep = slice(max(0, n - self.capacity), n)  # only the last `capacity` survive
        for k in self.specs:
            self.data[k][idx[keep]] = np.asarray(items[k])[keep]
        self.cursor = int((self.cursor + n) % self.capacity)
        self.size = int(min(self.capacity, self.size + n))
        self.added += int(n)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A uniform minibatch (with replacement) of filled slots, as torch tensors."""
        if self.size == 0:
            raise RuntimeError("sample() on an empty ReplayBuffer; add transitions first")
        return self.gather(self.rng.integers(0, self.size, size=int(batch_size)))

    def gather(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        """The transitions at slot indices `index` (all < len(self)) as torch tensors."""
        index = np.asarray(index)
        if index.size and (index.min() < 0 or index.max() >= self.size):
            raise IndexError(f"indices must lie in [0, {self.size}), got "
                             f"{index.min()}..{index.max()}")  # fmt: skip
        return {k: torch.from_numpy(v[index]) for k, v in self.data.items()}

    # ---- resume -------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write the filled slots, counters and generator state to one .npz (no pickle)."""
        meta = np.array([self.capacity, self.size, self.cursor, self.added], dtype=np.int64)
        state = self.rng.bit_generator.state
        rng = np.array([int(state["state"]["state"]), int(state["state"]["inc"]),
                        int(state["has_uint32"]), int(state["uinteger"])], dtype=object)
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")  # written whole, then renamed
        np.savez(tmp, _meta=meta, _rng=rng.astype(str),
                 **{k: v[: self.size] for k, v in self.data.items()})  # fmt: skip
        os.replace(tmp, path)

    def load(self, path: str | os.PathLike) -> None:
        """Restore what `save` wrote into this (identically specified) buffer."""
        with np.load(Path(path), allow_pickle=False) as f:
            capacity, size, cursor, added = (int(x) for x in f["_meta"])
            if capacity != self.capacity or set(f.files) - {"_meta", "_rng"} != set(self.specs):
                raise ValueError(f"{path} holds a different buffer (capacity {capacity}, "
                                 f"arrays {sorted(set(f.files) - {'_meta', '_rng'})})")  # fmt: skip
            for k in self.specs:
                self.data[k][:size] = f[k]
            s, inc, has, uint = (int(x) for x in f["_rng"])
        self.size, self.cursor, self.added = size, cursor, added
        state = self.rng.bit_generator.state
        state["state"] = {"state": s, "inc": inc}
        state["has_uint32"], state["uinteger"] = has, uint
        self.rng.bit_generator.state = state
