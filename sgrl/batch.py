"""The replay batch: the one type that the NumPy replay makes and the learner reads.

Pure data with no JAX: `sgrl.replay` builds it from NumPy arrays, and `sgrl.learner`
(which re-exports it as ``learner.Batch``) reads the same fields as JAX arrays.
"""

from __future__ import annotations

from typing import Any, NamedTuple

Array = Any
"""A NumPy array on the host, a jax.Array inside jit."""


class Batch(NamedTuple):
    """A replay batch; every field has a leading [B] ([S, B] under the seed vmap).

    For behaviour cloning (the "policy" head) only ``obs`` and ``action`` are read
    (expert (s, a) pairs).
    """

    obs: Array  # u8[B, h, w, 1]  s_t
    action: Array  # i32[B]  a_t
    obs_tp1: Array  # u8[B, h, w, 1]  s_{t+1}, for the TPG direction and the inverse model
    rewards: Array  # f32[B, n]  task rewards r_{t+1..t+n}
    guidance: Array  # f32[B, n]  guidance rewards stored at collection
    terminated: Array  # f32[B, n]
    truncated: Array  # f32[B, n]
    obs_tpn: Array  # u8[B, h, w, 1]  s_{t+m}, m = n or the first end
    obs_tp2: Array | None = None  # u8[B, h, w, 1]  s_{t+2}, valid where step t+1 is
    # in the window (terminated[:, 0] = truncated[:, 0] = 0); read by idm_frames = 3 only
