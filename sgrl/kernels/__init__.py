"""sgrl's fast paths: other formulations of the method's functions, chosen at the edge.

The method modules (``networks``, ``subgoals``, ``losses``, ``learner``) import nothing
from here: the encoder takes its conv → pool block as a function and the extractor
its top-k, both through ``learner.Backend`` in ``LearnerConfig.backend``. This package
builds them:

* ``convs``: the encoder's formulations (XLA's convolutions once per seed under vmap,
  on the space-to-depth grid; im2col matmuls; oneDNN's convolutions and the native
  pools) and ``per_seed``, the rule that runs a function once per vmapped seed;
* ``native``: the C++ kernels (``_native/``, built by ``pip install``: setup.py), their
  loading and FFI calls.

``backend(name)`` is the one choice a caller makes::

    from sgrl import kernels, learner
    cfg = learner.LearnerConfig(head="q", backend=kernels.backend())  # "auto"

The trainer resolves ``Config.kernels`` the same way (``sgrl.runs.learner_config``).
Every backend computes the same function; they differ in rounding (sums in another
order), so a run is a function of its config, seed and the backend it resolved to
(the run log names it).
"""

from __future__ import annotations

import functools

import jax

from sgrl import learner, networks, subgoals
from sgrl.choices import BACKENDS
from sgrl.kernels import convs, native

_PRESETS = {
    # name: (update/refresh encoder, act encoder, refresh products, seed_vmap, top-k)
    # The act encoder is XLA's at batch 1 everywhere: its default YNN convolutions beat
    # oneDNN's there (`make bench ARGS=learner`, docs/performance.md). The refresh runs
    # bf16 products on oneDNN: the cache is a snapshot already stale between refreshes,
    # and bf16 makes the refresh fit its budget (docs/performance.md). "map" runs the update
    # once per seed as one loop body, ~50x slower on XLA's convolutions, which lose
    # their fast path inside a loop body: "seed" unrolls the seeds instead.
    "native": ("onednn", "seed", "bf16", "map", "native"),
    "seed": ("seed", "seed", "fp32", "loop", "xla"),
    "xla": ("conv", "conv", "fp32", "batched", "xla"),
}
TOP_KS = ("native", "xla")


def resolve(name: str = "auto") -> str:
    """``name`` with "auto" replaced by the backend it runs here.

    Raises:
      ValueError: an unknown name, or "native" where the library is not built.
    """
    if name not in BACKENDS:
        raise ValueError(f"kernels must be one of {BACKENDS}, not {name!r}")
    if name == "auto":
        return "native" if native.available() else "seed"
    if name == "native" and not native.available():
        raise ValueError("kernels='native' needs sgrl's native kernels built and the CPU as "
                         f"JAX's backend: {native.REBUILD} builds them, or use 'auto'")
    return name


def backend(name: str = "auto", *, encoder: str | None = None, act: str | None = None,
            refresh_math: str | None = None, seed_vmap: str | None = None,
            top_k: str | None = None) -> learner.Backend:
    """The ``learner.Backend`` of ``name`` (``BACKENDS``), each part overridable.

    Args:
      name: the preset.
      encoder: the update's and the refresh's encoder formulation
        (``convs.IMPLS``, or "<conv>+<pool>").
      act: the act function's encoder formulation (batch 1).
      refresh_math: "fp32" or "bf16" (oneDNN's convolutions only) products in the refresh.
      seed_vmap: ``learner.SEED_VMAPS``.
      top_k: "native" (``native_top_k``) or "xla" (``subgoals.top_k_pairs``).

    Cached: the same choices give the same (hashable) backend, so jit does not retrace.
    """
    return _backend(resolve(name), encoder, act, refresh_math, seed_vmap, top_k)


@functools.cache
def _backend(resolved: str, encoder: str | None, act: str | None, refresh_math: str | None,
             seed_vmap: str | None, top_k: str | None) -> learner.Backend:
    enc, act_impl, math, vmap, tk = _PRESETS[resolved]
    enc, act_impl = encoder or enc, act or act_impl
    vmap, tk = seed_vmap or vmap, top_k or tk
    math = refresh_math or (math if "onednn" in enc else "fp32")
    if tk not in TOP_KS:
        raise ValueError(f"top_k must be one of {TOP_KS}, not {tk!r}")
    overridden = any(v is not None for v in (encoder, act, refresh_math, seed_vmap, top_k))
    label = (f"{resolved}{' (overridden)' if overridden else ''}: encoder {enc}, act {act_impl}, "
             f"refresh {enc} {math}, top-k {tk}, seed_vmap {vmap}")
    return learner.Backend(
        update_block=_block(enc), act_block=_block(act_impl),
        refresh_block=_block(enc, math), top_k=native_top_k if tk == "native" else
        subgoals.top_k_pairs, seed_vmap=vmap, per_seed=convs.per_seed, name=label)


def _block(impl: str, conv_math: str = "fp32") -> networks.Block:
    if impl == "conv" and conv_math == "fp32":
        return networks.conv_pool_block  # the reference itself
    return convs.make_block(impl, conv_math)


def native_top_k(keys: jax.Array, query: jax.Array, mask: jax.Array, k: int) -> jax.Array:
    """``subgoals.TopK`` by ``native.dot_top_k``: the scores computed as they are selected
    (64 queries over N = 10,000: 0.35 ms, against 1.32 for XLA's matmul and TopK;
    ``make bench ARGS=learner``, results/bench.md). Other dtypes, or k > N, take
    ``subgoals.top_k_pairs``. The two pick the same pairs except between scores within
    rounding of each other (the sums run in another order)."""
    keys, query = jax.lax.stop_gradient(keys), jax.lax.stop_gradient(query)
    if keys.dtype == query.dtype == jax.numpy.float32 and k <= len(keys):
        return native.dot_top_k(query, keys, mask.astype(bool), k)
    return subgoals.top_k_pairs(keys, query, mask, k)
