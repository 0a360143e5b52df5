"""Own-observation history: the map from a learner's observation stream to a network's input.

The paper's policy and critic see the current observation o_t only. A local observation holds
the other agents' relative positions but not their velocities, so the networks cannot tell
where a neighbour is heading; a frame difference or a short stack of frames carries that
information (docs/algorithm.md, "Own-observation history"). The kinds
(`run_contract.options.HistoryKind`), for observations of size D:

- ``none``:  o_t                                    (D, the paper; the default)
- ``diff``:  [o_t, o_t − o_{t−1}]                    (2D)
- ``stack``: [o_t, o_{t−1}, ..., o_{t−k+1}]           (kD, newest first)

History never crosses an episode boundary: at an episode's first observation o_0 the missing
earlier ones are o_0 itself (o_{−1} := o_0), so the difference is 0 there and the stack repeats
o_0 until k observations of the episode exist. Row b's observation at step t of an iteration is
an episode's first when t = 0 (every iteration starts with a reset of all B episodes) or when
step t − 1 ended that row's episode (terminated or truncated: the observation recorded after
an end is the reset observation of the next episode, the final one is the step's next_obs).

Everything goes through a frame buffer: (..., m, D), the last m = `History.n_frames`
observations newest first. The functions are pure (numpy in, new numpy out) and elementwise
over rows, so acting on a chunk of the B episodes gives bit for bit the rows of the whole batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from run_contract.options import HistoryKind, option


def start_frames(obs: np.ndarray, m: int) -> np.ndarray:
    """The buffer at an episode's first observation: obs (..., D) → (..., m, D), every slot obs."""
    return np.repeat(obs[..., None, :], m, axis=-2)


def push(frames: np.ndarray, obs: np.ndarray, first: np.ndarray) -> np.ndarray:
    """The buffer after observing obs: frames (..., m, D), obs (..., D), first (...) bool (obs
    is the first of its episode) → (..., m, D). Rows that continue their episode shift by one
    (obs newest, the oldest drops out); rows where `first` restart at obs (`start_frames`)."""
    shifted = np.concatenate([obs[..., None, :], frames[..., :-1, :]], axis=-2)
    restart = start_frames(obs, frames.shape[-2])
    return np.where(np.asarray(first, dtype=bool)[..., None, None], restart, shifted)


def rollout_frames(obs: np.ndarray, ends: np.ndarray, m: int) -> np.ndarray:
    """The buffer at every step of an iteration: obs (T, B, D) the observations acted on, ends
    (T, B) bool (step t ended the row's episode: terminated or truncated) → (T, B, m, D).
    Step 0 starts every row; step t > 0 starts the rows that step t − 1 ended."""
    out = np.empty((*obs.shape[:2], m, obs.shape[2]), dtype=obs.dtype)
    frames = start_frames(obs[0], m)
    out[0] = frames
    for t in range(1, obs.shape[0]):
        frames = push(frames, obs[t], ends[t - 1])
        out[t] = frames
    return out


def next_frames(frames: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """The buffer at each step's next observation: frames (T, B, m, D) from `rollout_frames`,
    next_obs (T, B, D) (o_{t+1} before any reset: at an episode's end its final observation)
    → (T, B, m, D). The next observation continues the episode of o_t, so the buffer shifts
    in every row; where the episode goes on it equals the next step's buffer."""
    return push(frames, next_obs, np.zeros(next_obs.shape[:-1], dtype=bool))


@dataclass(frozen=True)
class History:
    """One network's input features: `kind` a HistoryKind, `k` the frames of 'stack'."""

    kind: HistoryKind = HistoryKind.NONE
    """'none', 'diff' or 'stack' (a string becomes its HistoryKind)."""
    k: int = 4
    """observations 'stack' concatenates (ignored by the other kinds)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", option(HistoryKind, self.kind, "history"))
        if self.k < 2:
            raise ValueError(f"history frames must be >= 2, got {self.k}")

    @property
    def n_frames(self) -> int:
        """m, the observations the features are made of: 1 (none), 2 (diff), k (stack)."""
        frames = {HistoryKind.NONE: 1, HistoryKind.DIFF: 2, HistoryKind.STACK: self.k}
        return frames[self.kind]

    def dim(self, obs_dim: int) -> int:
        """Feature size for observations of size D = obs_dim: D, 2D or kD."""
        return self.n_frames * obs_dim

    def features(self, frames: np.ndarray) -> np.ndarray:
        """The network input from a buffer: frames (..., m, D) → (..., dim(D))."""
        if self.kind is HistoryKind.NONE:
            return frames[..., 0, :]
        if self.kind is HistoryKind.DIFF:
            now, before = frames[..., 0, :], frames[..., 1, :]
            return np.concatenate([now, now - before], axis=-1)
        return frames.reshape(*frames.shape[:-2], -1)

    def rollout(
        self, obs: np.ndarray, ends: np.ndarray, next_obs: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Features of an iteration's samples: obs (T, B, D), ends (T, B) bool, next_obs
        (T, B, D) or None → ((T, B, F), (T, B, F) or None), F = dim(D): the features of each
        o_t, and of each o_{t+1} (for the value bootstrap; the final observation at an
        episode's end, with the history of the episode it ends). 'none' returns the arrays
        themselves."""
        if self.kind is HistoryKind.NONE:
            return obs, next_obs
        frames = rollout_frames(obs, ends, self.n_frames)
        if next_obs is None:
            return self.features(frames), None
        return self.features(frames), self.features(next_frames(frames, next_obs))
