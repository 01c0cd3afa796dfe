"""The observation history a vision policy sees: how it is built online and from recorded episodes.

A history holds the last ``k`` per-step feature vectors ``[s_t ⊕ embedding_t]``, oldest first.
Until ``k`` steps of an episode exist, the first step is repeated in front (so a policy sees a
full, constant history at take-off instead of zeros). Training (from recorded episodes), the
training rollouts (this buffer) and the runtimes (inside the pipeline graph,
:class:`skydodge.policies.networks.VisionPipeline`'s ``fresh`` and ``past``, tested against this buffer) use
exactly this rule.
"""

from __future__ import annotations

import numpy as np


class HistoryBuffer:
    """Online history of fixed length ``k`` (reset at each episode start)."""

    def __init__(self, k: int, dim: int) -> None:
        if k < 1:
            raise ValueError(f"history length must be >= 1, got {k}")
        self.k, self.dim = k, dim
        self._buf = np.zeros((k, dim), np.float32)
        self._n = 0

    def reset(self) -> None:
        self._n = 0

    def push(self, features: np.ndarray) -> np.ndarray:
        """Add this step's features; returns the (k, dim) history including them."""
        f = np.asarray(features, np.float32).reshape(self.dim)
        if self._n == 0:
            self._buf[:] = f
        else:
            self._buf[:-1] = self._buf[1:]
            self._buf[-1] = f
        self._n += 1
        return self._buf.copy()


def history_indices(episode: np.ndarray, k: int) -> np.ndarray:
    """Row indices (N, k) that form each step's history in a table of concatenated episodes.

    ``episode`` (N,) is the episode id of each row, rows of an episode contiguous and in time order.
    """
    n = episode.shape[0]
    idx = np.arange(n)
    starts = np.r_[0, np.flatnonzero(np.diff(episode) != 0) + 1]
    first = np.repeat(starts, np.diff(np.r_[starts, n]))
    offsets = np.arange(-(k - 1), 1)
    return np.maximum(idx[:, None] + offsets[None, :], first[:, None])
