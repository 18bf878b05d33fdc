"""Uniform experience replay: a numpy ring buffer of named fields, sampled with replacement.

One buffer type serves DDQN (state, action, reward, next state, terminal) and MADDPG (joint
observations and actions): the fields are declared once as name -> (shape, dtype). Sampling
draws from a seeded numpy Generator owned by the buffer, so the same seed and the same adds
give the same minibatches.
"""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    def __init__(
        self,
        capacity: int,
        fields: dict[str, tuple[tuple[int, ...], np.dtype | type]],
        rng: np.random.Generator,
    ):
        self.capacity = int(capacity)
        self.data = {
            name: np.zeros((self.capacity, *shape), dtype=dtype)
            for name, (shape, dtype) in fields.items()
        }
        self.rng = rng
        self.pos = 0  # next slot to write
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **item) -> None:
        if item.keys() != self.data.keys():
            raise KeyError(f"replay add needs fields {sorted(self.data)}, got {sorted(item)}")
        for name, value in item.items():
            self.data[name][self.pos] = value
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample_indices(self, batch_size: int) -> np.ndarray:
        return self.rng.integers(0, self.size, size=batch_size)

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        idx = self.sample_indices(batch_size)
        return {name: arr[idx] for name, arr in self.data.items()}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The filled part of the buffer and its write position, for resuming training
        exactly (checkpoints leave the replay out; `skycell train` keeps it beside them)."""
        out = {f"field_{k}": v[: self.size] for k, v in self.data.items()}
        out["pos"] = np.array(self.pos)
        out["capacity"] = np.array(self.capacity)
        return out

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        if int(arrays["capacity"]) != self.capacity:
            raise ValueError(
                f"replay capacity {int(arrays['capacity'])} saved, {self.capacity} configured"
            )
        for k, v in self.data.items():
            saved = arrays[f"field_{k}"]
            v[: len(saved)] = saved
            self.size = len(saved)
        self.pos = int(arrays["pos"])
