"""Expert memory and exact top-k sub-goal extraction (pure; no side effects).

The memory holds the expert frames once (uint8) and the pairs (ŝ_i, ŝ'_i) as
index pairs into them, a validity mask (dropping pairs is a mask, never a new
shape, so nothing recompiles) and a cache of φ over the frames, computed with
the encoder parameters of the last ``refresh``. Keys and values are computed
from the cache on every call, so they are differentiable in W^k and W^v and
the top-k is exact over the whole memory with the current W^k:

    k_i = W^k φ(ŝ_i)                         K = 16
    v_i = W^v (φ(ŝ_i) − φ(ŝ'_i))             V = 8
    α   = softmax of ⟨W^k φ(s), k_i⟩ over the top-k pairs (exact ``lax.top_k``)
    ĝ   = ReLU(Σ α_i v_i),  g = ĝ/‖ĝ‖, and g = 0 when ‖ĝ‖ < ε.

The top-k chooses the pairs by a ``similarity`` of the query q = W^k φ(s) to the
keys (``SIMILARITIES``): "dot", the largest inner products ⟨q, k_i⟩ (maximum inner
product search), or "l2", the closest keys, −‖q − k_i‖², the paper's KD-tree; it
orders the keys as q·k_i − ½‖k_i‖² does, one more column of the same exact top-k.
Either way the chosen pairs are weighted by the inner product, as the paper writes.

The cache is data: no gradient flows into the encoder through it.
"""

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from sgrl.choices import SIMILARITIES
from sgrl.networks import Encoder

EPS = 1e-6
"""Norms below this count as zero: g = 0 and cosines = 0 (never NaN)."""


@flax.struct.dataclass
class Memory:
    """The expert memory D = {(ŝ_i, ŝ'_i)}.

    Attributes:
      frames: u8[F, h, w, 1], every expert frame stored once.
      pairs: i32[N, 2], (ŝ_i, ŝ'_i) as indices into ``frames``.
      mask: bool[N] (``[S, N]`` for S seeds), which pairs may be selected.
      cache: f32[F, H] (``[S, F, H]``), φ of every frame at the last refresh.
      pixel_mean, pixel_basis: f32[D], f32[D, P] with D = h·w·c: the mean and the top P
        principal components of the expert frames (scaled to [0, 1]), fixed when the
        memory is built; P = 0 unless ``make_memory(pixel_dim=P)``.
      pixel_keys: f32[N, P], each pair's ŝ_i in those components (``similarity="pixels"``).
      pixel_values: f32[N, P], each pair's ŝ_i − ŝ'_i in those components (the sub-goal
        of ``pixel_subgoal``, for ``guidance_space="pixels"``).
    """

    frames: jax.Array
    pairs: jax.Array
    mask: jax.Array
    cache: jax.Array
    pixel_mean: jax.Array
    pixel_basis: jax.Array
    pixel_keys: jax.Array
    pixel_values: jax.Array


def pixel_components(frames: np.ndarray, dim: int, sample: int = 2048):
    """The mean f32[D] and top ``dim`` principal directions f32[D, dim] of frames/255.

    Computed by an SVD of at most ``sample`` frames taken at even strides (deterministic:
    a function of the frames alone).
    """
    x = np.asarray(frames, np.float32).reshape(len(frames), -1) / 255.0
    sub = x[np.linspace(0, len(x) - 1, min(sample, len(x))).astype(int)]
    mean = sub.mean(0)
    _, _, vt = np.linalg.svd(sub - mean, full_matrices=False)
    basis = vt[:dim].T
    if basis.shape[1] < dim:  # fewer frames than components: pad with zero directions
        basis = np.pad(basis, [(0, 0), (0, dim - basis.shape[1])])
    return mean, basis.astype(np.float32)


def make_memory(frames, pairs, mask=None, hidden: int = 64, pixel_dim: int = 0) -> Memory:
    """Builds a single-seed memory with an all-zero cache (call ``refresh`` next).

    Args:
      frames: u8[F, h, w, 1] expert frames.
      pairs: int[N, 2] indices into ``frames``.
      mask: optional bool[N]; all pairs are valid by default.
      hidden: H, the encoder width.
      pixel_dim: P, the principal components of the frames that ``similarity="pixels"``
        searches in (0: none).

    Returns:
      A ``Memory`` whose cache is f32[F, H] zeros.
    """
    frames = np.asarray(frames)
    pairs = np.asarray(pairs, dtype=np.int32)
    if frames.dtype != np.uint8 or frames.ndim != 4:
        raise ValueError(f"frames must be u8[F,h,w,c], got {frames.dtype}{frames.shape}")
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"pairs must be [N, 2], got {pairs.shape}")
    if pairs.size and (pairs.min() < 0 or pairs.max() >= len(frames)):
        raise ValueError("pairs index outside frames")
    mask = np.ones(len(pairs), bool) if mask is None else np.asarray(mask, bool)
    if mask.shape != (len(pairs),):
        raise ValueError(f"mask must be bool[{len(pairs)}], got {mask.shape}")
    cache = jnp.zeros((len(frames), hidden), jnp.float32)
    D = int(np.prod(frames.shape[1:]))
    if pixel_dim > 0:
        mean, basis = pixel_components(frames, pixel_dim)
        project = lambda i: (frames[i].reshape(len(i), -1) / np.float32(255.0) - mean) @ basis  # noqa: E731
        keys = project(pairs[:, 0])
        vals = keys - project(pairs[:, 1])
    else:
        mean, basis = np.zeros(D, np.float32), np.zeros((D, 0), np.float32)
        keys = vals = np.zeros((len(pairs), 0), np.float32)
    return Memory(jnp.asarray(frames), jnp.asarray(pairs), jnp.asarray(mask), cache,
                  jnp.asarray(mean), jnp.asarray(basis), jnp.asarray(keys, jnp.float32),
                  jnp.asarray(vals, jnp.float32))


def seed_axes(memory: Memory) -> Memory:
    """The ``jax.vmap`` in_axes prefix of a memory whose cache and mask carry ``[S]``."""
    del memory
    return Memory(frames=None, pairs=None, mask=0, cache=0, pixel_mean=None,
                  pixel_basis=None, pixel_keys=None, pixel_values=None)


def broadcast_seeds(memory: Memory, num_seeds: int) -> Memory:
    """Gives a single-seed memory's cache and mask a leading ``[S]`` axis."""
    tile = lambda x: jnp.broadcast_to(x, (num_seeds, *x.shape))  # noqa: E731
    return memory.replace(mask=tile(memory.mask), cache=tile(memory.cache))


def drop_pairs(memory: Memory, key: jax.Array, rate: float) -> Memory:
    """Masks out each valid pair with probability ``rate`` (same shapes: no recompile)."""
    keep = jax.random.uniform(key, memory.mask.shape) >= rate
    return memory.replace(mask=memory.mask & keep)


def init_extractor(key: jax.Array, hidden: int = 64, key_dim: int = 16, value_dim: int = 8):
    """Extractor parameters {"w_k": f32[H, K], "w_v": f32[H, V]} (LeCun normal)."""
    k_k, k_v = jax.random.split(key)
    init = jax.nn.initializers.lecun_normal()
    return {"w_k": init(k_k, (hidden, key_dim)), "w_v": init(k_v, (hidden, value_dim))}


def refresh(encoder_params: Any, memory: Memory, *, encoder: Encoder | None = None,
            chunk_size: int = 256) -> Memory:
    """Re-encodes every frame into the cache, ``chunk_size`` frames at a time.

    Args:
      encoder_params: parameters of ``encoder`` (``{"params": ...}``).
      memory: a single-seed memory (vmap over seeds with ``in_axes=(0, None)``
        and ``out_axes=seed_axes(memory)``).
      encoder: the φ module; ``Encoder()`` by default.
      chunk_size: frames per chunk (static); bounds the activation memory.

    Returns:
      The memory with ``cache`` = stop_gradient(φ(frames)), f32[F, H].
    """
    encoder = encoder or Encoder(hidden=memory.cache.shape[-1])
    frames = memory.frames
    num = frames.shape[0]
    chunks = -(-num // chunk_size)
    pad = [(0, chunks * chunk_size - num)] + [(0, 0)] * (frames.ndim - 1)
    frames = jnp.pad(frames, pad).reshape(chunks, chunk_size, *frames.shape[1:])
    cache = jax.lax.map(lambda f: encoder.apply(encoder_params, f), frames)
    cache = cache.reshape(chunks * chunk_size, -1)[:num]  # [F, H]
    return memory.replace(cache=jax.lax.stop_gradient(cache))


def keys(extractor_params: Any, memory: Memory, idx: jax.Array | None = None) -> jax.Array:
    """k_i = W^k φ(ŝ_i) for the pairs ``idx`` (all by default): f32[len, K]."""
    cache = jax.lax.stop_gradient(memory.cache)
    if idx is None:  # project the frames, then gather K, not H, floats per pair
        return (cache @ extractor_params["w_k"])[memory.pairs[:, 0]]
    return cache[memory.pairs[idx, 0]] @ extractor_params["w_k"]


def values(extractor_params: Any, memory: Memory, idx: jax.Array | None = None) -> jax.Array:
    """v_i = W^v (φ(ŝ_i) − φ(ŝ'_i)) for the pairs ``idx`` (all by default): f32[len, V]."""
    pairs = memory.pairs if idx is None else memory.pairs[idx]
    cache = jax.lax.stop_gradient(memory.cache)
    return (cache[pairs[:, 0]] - cache[pairs[:, 1]]) @ extractor_params["w_v"]


def safe_normalize(x: jax.Array, eps: float = EPS) -> tuple[jax.Array, jax.Array]:
    """(x/‖x‖, ‖x‖), with x/‖x‖ = 0 when ‖x‖ < eps; finite value and gradient."""
    sq = jnp.sum(jnp.square(x), axis=-1, keepdims=True)
    small = sq < eps**2
    norm = jnp.sqrt(jnp.where(small, 1.0, sq))  # sqrt'(0) is inf: keep it off the tape
    return jnp.where(small, 0.0, x / norm), jnp.where(small, 0.0, norm)[..., 0]


def top_k_masked(scores: jax.Array, mask: jax.Array, k: int):
    """Exact top-k of ``scores`` f32[N] over ``mask`` bool[N]; masked pairs are −inf first.

    Returns:
      (values f32[k], idx i32[k]); ties go to the lower index.
    """
    return jax.lax.top_k(jnp.where(mask, scores, -jnp.inf), k)


def top_k_pairs(keys: jax.Array, query: jax.Array, mask: jax.Array, k: int) -> jax.Array:
    """The pairs i32[k] of the k largest scores ``keys @ query`` over ``mask``, exactly
    (``top_k_masked`` on XLA's matmul).

    This is the default ``TopK``; ``sgrl.kernels.native_top_k`` computes the scores as
    it selects, faster on CPU, and picks the same pairs except between scores within
    rounding of each other. No gradient: the caller recomputes the chosen scores.
    """
    keys, query = jax.lax.stop_gradient(keys), jax.lax.stop_gradient(query)
    return top_k_masked(keys @ query, mask, k)[1]


TopK = Callable[[jax.Array, jax.Array, jax.Array, int], jax.Array]
"""``top_k(keys f32[N, K], query f32[K], mask bool[N], k) -> i32[k]``, as ``top_k_pairs``."""


def search_keys(keys: jax.Array, query: jax.Array, similarity: str = "dot"):
    """The (keys, query) whose inner products order the pairs as ``similarity`` does.

    "dot" returns them unchanged; "l2" appends −½‖k_i‖² to each key and 1 to the query,
    so that ⟨q', k'_i⟩ = q·k_i − ½‖k_i‖² = ½(‖q‖² − ‖q − k_i‖²): the largest inner
    product is the closest key, exactly, on the same top-k.
    """
    if similarity == "dot":
        return keys, query
    if similarity == "l2":
        norms = -0.5 * jnp.sum(jnp.square(keys), axis=-1, keepdims=True)
        return (jnp.concatenate([keys, norms], -1),
                jnp.concatenate([query, jnp.ones((1,), query.dtype)]))
    raise ValueError(f"similarity must be one of {SIMILARITIES}, got {similarity!r}")


def pixel_query(memory: Memory, obs: jax.Array) -> jax.Array:
    """A frame u8[h, w, c] in the memory's principal components: f32[P]."""
    x = obs.reshape(-1).astype(jnp.float32) / 255.0
    return (x - memory.pixel_mean) @ memory.pixel_basis


def extract(extractor_params: Any, phi: jax.Array, memory: Memory, k: int = 5,
            eps: float = EPS, similarity: str = "dot",
            obs: jax.Array | None = None,
            top_k: TopK = top_k_pairs) -> tuple[jax.Array, dict]:
    """The sub-goal g(s) of one state (vmap over states with ``in_axes=(None, 0, None)``).

    Args:
      extractor_params: {"w_k": f32[H, K], "w_v": f32[H, V]}.
      phi: f32[H], φ(s). Callers decide whether gradient flows into it.
      memory: a single-seed ``Memory`` with N ≥ k pairs.
      k: how many pairs to attend to (static).
      eps: ‖ĝ‖ below this gives g = 0.
      similarity: how the top-k chooses the pairs (``SIMILARITIES``): "dot" or "l2" on
        the learned keys, or "pixels", the closest ŝ_i to ``obs`` in the expert frames'
        principal components (fixed: the choice does not move as φ learns or the cache
        is refreshed; the chosen pairs are still weighted by ⟨W^k φ(s), k_i⟩).
      obs: u8[h, w, c], the state's frame; needed by "pixels" only.
      top_k: how the exact top-k is computed (``TopK``; the caller's backend).

    Returns:
      g f32[V] (unit norm or zero) and aux: "idx" i32[k] chosen pairs, "weights"
      f32[k] softmax weights (0 for masked picks), "scores" f32[k], "g_norm" f32[].
    """
    query = phi @ extractor_params["w_k"]  # [K]
    # The exact top-k over all N scores chooses the pairs; the chosen k scores are then
    # recomputed from their own keys. Same values, and the gradient of a top-k is
    # the selection, so it is the same gradient too, but it flows through k keys,
    # not a dense [N] cotangent and two N-sized matmuls (ours' update 81 → 74 ms).
    if similarity == "pixels":
        if obs is None or memory.pixel_keys.shape[-1] == 0:
            raise ValueError('similarity="pixels" needs the state\'s frame (obs) and a memory '
                             "built with make_memory(pixel_dim=P > 0)")
        idx = top_k(*search_keys(memory.pixel_keys, pixel_query(memory, obs), "l2"),
                    memory.mask, k)
    else:
        idx = top_k(*search_keys(keys(extractor_params, memory), query, similarity),
                    memory.mask, k)
    valid = memory.mask[idx]  # a masked pick: fewer than k valid pairs
    top = jnp.where(valid, keys(extractor_params, memory, idx) @ query, -jnp.inf)
    # A masked pick has score −inf; give it the lowest finite logit, then weight 0, so
    # an all-masked memory yields α = 0 and g = 0 instead of NaN.
    logits = jnp.where(valid, top, jnp.finfo(top.dtype).min)
    weights = jax.nn.softmax(logits) * valid
    g_hat = jax.nn.relu(weights @ values(extractor_params, memory, idx))  # [V]
    g, g_norm = safe_normalize(g_hat, eps)
    return g, {"idx": idx, "weights": weights, "scores": top, "g_norm": g_norm}


def pixel_subgoal(memory: Memory, obs: jax.Array, k: int = 5, eps: float = EPS,
                  top_k: TopK = top_k_pairs) -> jax.Array:
    """A fixed sub-goal of one state in the expert frames' principal components, f32[P].

    The mean of ŝ_i − ŝ'_i over the k expert pairs whose ŝ_i is closest to ``obs``
    (exact top-k, valid pairs only), normalized (0 when no pair is valid or the mean is
    below ``eps``). It uses no parameter: a function of the expert data and the frame
    alone, so the guidance reward built on it (``guidance_space="pixels"``, beyond the
    paper) does not move as the agent learns.
    """
    if memory.pixel_keys.shape[-1] == 0:
        raise ValueError("pixel_subgoal needs a memory built with make_memory(pixel_dim=P > 0)")
    idx = top_k(*search_keys(memory.pixel_keys, pixel_query(memory, obs), "l2"),
                memory.mask, k)
    valid = memory.mask[idx].astype(jnp.float32)
    mean = valid @ memory.pixel_values[idx] / jnp.maximum(jnp.sum(valid), 1.0)
    return safe_normalize(mean, eps)[0]
