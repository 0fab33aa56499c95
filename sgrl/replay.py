"""Host-side NumPy replay for S seeds at once, with n-step sampling.

Layout: one ring of `capacity` slots per seed, stacked as `[S, capacity, ...]`.
Slot `i` holds a frame, and, when `valid[s, i]`, the transition that leaves it
(action, reward, guidance, terminated, truncated); its next state is the frame in
slot `i + 1`. Every frame is stored once: an episode of T steps takes T + 1
slots (the last frame has no outgoing transition), and gymnasium's autoreset
dummy step is never stored because the actor resets explicitly.

The slot at the write head is the newest frame and is never valid, so an
n-step window that reaches it stops there and bootstraps from that frame (a
shorter, still correct, return); windows never run into older data.

Several environments per seed (`streams = k`, `Config.envs_per_seed`) each write
their own ring of `capacity / k` slots: rows `s * k + j`, so the arrays are
`[S * k, capacity / k, ...]` and a seed still holds `capacity` transitions. Windows
never cross rows, and a seed's batch is drawn uniformly over all its rows' valid
slots — with k = 1 the very draws of a one-stream buffer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sgrl import seeding
from sgrl.batch import Batch

_TRANSITION_FIELDS = ("action", "reward", "guidance", "terminated", "truncated")


class Replay:
    """A ring buffer per stream (one stream per seed unless `streams` > 1).

    Writing methods take arrays with a leading `[S * streams]` (one row per stream,
    `s * streams + j`); `size` and `sample` answer per seed, `[S]`.

    Args:
      num_seeds: S.
      capacity: slots per seed (frames, and so transitions, since each frame is stored
        once), split evenly over its streams.
      obs_shape: shape of one observation, e.g. (80, 80, 1).
      n_step: length of the sampled return windows.
      seeds: one integer per seed; sampling uses `np.random.default_rng` per seed, so the
        batches of seed i do not depend on how many other seeds run beside it.
      streams: environments per seed, each with its own ring of `capacity / streams` slots.
      with_tp2: also gather s_{t+2} into `Batch.obs_tp2` (only a learner with
        `idm_frames = 3` reads it; the others are spared the copy).
    """

    def __init__(self, num_seeds: int, capacity: int, obs_shape: tuple[int, ...],
                 n_step: int, seeds: list[int], streams: int = 1, with_tp2: bool = False):
        if streams < 1 or capacity % streams:
            raise ValueError(f"replay capacity {capacity} must split evenly over {streams} "
                             "stream(s) per seed")
        if capacity // streams <= n_step + 1:
            raise ValueError(f"replay capacity {capacity} per seed ({capacity // streams} per "
                             f"stream) must exceed n_step + 1 = {n_step + 1} per stream")
        if len(seeds) != num_seeds:
            raise ValueError(f"need one sampling seed per seed: got {len(seeds)} for {num_seeds}")
        S, R, C = num_seeds, num_seeds * streams, capacity // streams
        self.num_seeds, self.streams, self.num_rows = S, streams, R
        self.capacity, self.n_step = C, n_step  # (capacity: slots per row)
        self.with_tp2 = with_tp2
        self.frames = np.zeros((R, C, *obs_shape), np.uint8)
        self.action = np.zeros((R, C), np.int32)
        self.reward = np.zeros((R, C), np.float32)
        self.guidance = np.zeros((R, C), np.float32)
        self.terminated = np.zeros((R, C), bool)
        self.truncated = np.zeros((R, C), bool)
        self.valid = np.zeros((R, C), bool)
        self.head = np.zeros(R, np.int64)  # slot of each row's newest frame
        self.started = np.zeros(R, bool)
        self.rngs = [seeding.rng(s, seeding.REPLAY)
                     for s in seeds]
        self._rows = np.arange(R)

    # ------------------------------------------------------------------ writing
    def bytes_per_seed(self) -> int:
        """Bytes the buffer holds for one seed."""
        arrays = (self.frames, self.action, self.reward, self.guidance,
                  self.terminated, self.truncated, self.valid)
        return sum(a.nbytes for a in arrays) // self.num_seeds

    def start(self, obs: np.ndarray, which: np.ndarray | None = None) -> None:
        """Stores the first frame of a new episode for the rows in `which` (default: all).

        Args:
          obs: u8[R, *obs_shape]; only the rows in `which` are read.
          which: bool[R] or None.
        """
        which = np.ones(self.num_rows, bool) if which is None else np.asarray(which, bool)
        s = self._rows[which]
        # A row that already holds frames moves to a fresh slot; the frame it leaves
        # (the previous episode's last state) keeps valid=False.
        self.head[s] = np.where(self.started[s], (self.head[s] + 1) % self.capacity, self.head[s])
        self._write_frame(s, obs[s])
        self.started[s] = True

    def add(self, action, reward, guidance, terminated, truncated, next_obs,
            which: np.ndarray | None = None) -> None:
        """Appends one complete transition to each row in `which` (default: every row),
        leaving that row's current frame.

        Args:
          action: i32[R]; reward, guidance: f32[R]; terminated, truncated: bool[R];
          next_obs: u8[R, *obs_shape], the state the transition arrives in. Only the
            rows in `which` (bool[R] or None) are read.
        """
        which = np.ones(self.num_rows, bool) if which is None else np.asarray(which, bool)
        s = self._rows[which]
        if not self.started[s].all():
            raise RuntimeError("Replay.add before Replay.start: store each episode's first frame")
        h = self.head[s]
        for name, value in zip(_TRANSITION_FIELDS,
                               (action, reward, guidance, terminated, truncated), strict=True):
            getattr(self, name)[s, h] = np.asarray(value)[s]
        self.valid[s, h] = True
        self.head[s] = (h + 1) % self.capacity
        self._write_frame(s, np.asarray(next_obs)[s])

    def _write_frame(self, s: np.ndarray, obs: np.ndarray) -> None:
        h = self.head[s]
        self.frames[s, h] = obs
        self.valid[s, h] = False  # the newest frame has no outgoing transition yet

    # ----------------------------------------------------------------- sampling
    def size(self) -> np.ndarray:
        """i64[S]: the number of sampleable transitions per seed (all its streams)."""
        return self.valid.reshape(self.num_seeds, -1).sum(axis=1)

    def sample(self, batch_size: int, rngs: list[np.random.Generator] | None = None) -> Batch:
        """Draws `batch_size` n-step windows per seed, uniformly over its valid slots.

        Args:
          batch_size: B.
          rngs: one generator per seed to draw with instead of the buffer's own (which
            then stay untouched: a diagnostic draw does not change the training batches).

        Returns:
          A `Batch` of NumPy arrays with leading `[S, B]`.
        """
        sizes = self.size()
        if (sizes < 1).any():
            raise ValueError(f"cannot sample: transitions per seed {sizes.tolist()}")
        k, C = self.streams, self.capacity
        valid = self.valid.reshape(self.num_seeds, k * C)  # a seed's streams, end to end
        flat = np.stack([rng.choice(np.flatnonzero(v), batch_size)
                         for rng, v in zip(rngs or self.rngs, valid, strict=True)])  # [S, B]
        rows = np.arange(self.num_seeds)[:, None] * k + flat // C
        return self.gather(flat % C, rows)

    def gather(self, idx: np.ndarray, rows: np.ndarray | None = None) -> Batch:
        """Builds the n-step windows that start at slots `idx` i64[S, B] of `rows` i64[S, B]
        (default: row s for seed s, the one-stream layout)."""
        n, C = self.n_step, self.capacity
        if rows is None:
            rows = np.broadcast_to(np.arange(idx.shape[0])[:, None], idx.shape)
        s = rows[..., None]
        window = (idx[..., None] + np.arange(n)) % C  # [S, B, n]
        term = self.terminated[s, window]
        trunc = self.truncated[s, window]
        ended = term | trunc
        # Step k is in the window while its slot holds a transition (the write head holds
        # none) and no earlier step ended the episode.
        cont = self.valid[s, window]
        cont[..., 1:] &= ~ended[..., :-1]
        live = np.cumprod(cont, axis=-1, dtype=bool)  # [S, B, n]
        last = live.sum(-1) - 1  # [S, B]; >= 0 because sampled slots are valid
        # A window stopped by the head, not by an end, bootstraps from the head's frame:
        # mark it as a truncation so the loss discounts by the steps actually taken.
        at_last = np.arange(n) == last[..., None]
        cut = at_last & ~ended & (last < n - 1)[..., None]
        s2 = rows
        f32 = np.float32
        return Batch(
            obs=self.frames[s2, idx],
            action=self.action[s2, idx],
            obs_tp1=self.frames[s2, (idx + 1) % C],
            rewards=np.where(live, self.reward[s, window], 0).astype(f32),
            guidance=np.where(live, self.guidance[s, window], 0).astype(f32),
            terminated=(term & live).astype(f32),
            truncated=((trunc | cut) & live).astype(f32),
            obs_tpn=self.frames[s2, (idx + last + 1) % C],
            obs_tp2=self.frames[s2, (idx + 2) % C] if self.with_tp2 else None,
        )

    # ------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Arrays for the checkpoint (RNG states go in `rng_states`, as JSON)."""
        names = ("frames", "valid", "head", "started", *_TRANSITION_FIELDS)
        return {name: getattr(self, name) for name in names}

    def rng_states(self) -> list[dict]:
        return [rng.bit_generator.state for rng in self.rngs]

    def load_state_dict(self, arrays: dict[str, Any], rng_states: list[dict]) -> None:
        for name, value in arrays.items():
            current = getattr(self, name)
            value = np.asarray(value)
            if value.shape != current.shape:
                raise ValueError(f"replay checkpoint field {name!r} has shape {value.shape}, "
                                 f"this run expects {current.shape}")
            current[...] = value
        for rng, state in zip(self.rngs, rng_states, strict=True):
            rng.bit_generator.state = state
