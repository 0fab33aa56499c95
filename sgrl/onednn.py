"""oneDNN convolutions as XLA FFI calls: the encoder's fastest CPU convolutions here.

XLA's CPU convolutions (Eigen) need the weight gradient's operands transposed
([C, H, W, B] and [H, W, B, F]). Per layer and pass on this machine they take from
about oneDNN's time (the second layer's input gradient) to 3.8 × it (the weight
gradients), transposes included (``python -m experiments.bench_layers``;
``results/bench_learner_session6.md``).
``sgrl/_native/onednn_conv.cc`` wraps oneDNN's forward, backward-data and
backward-weights convolutions (NHWC activations, HWIO kernels: no transposes)
as three FFI handlers; this module builds, loads and calls them.

Build (the Makefile does it after installing; needs g++ and the
``onednn-devel-cpu-gomp`` wheel, a Linux x86-64 dependency of sgrl)::

    python -m sgrl.onednn build

Without the library (another OS, no compiler, a GPU backend) ``available()`` is
False and the encoder's ``impl="auto"`` falls back to XLA's convolutions
(``impl="seed"``): the same function, another rounding.
"""

import ctypes
import functools
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

SOURCE = Path(__file__).parent / "_native" / "onednn_conv.cc"
LIBRARY = SOURCE.with_name("libsgrl_onednn.so")
_HANDLERS = {"fwd": "SgrlOnednnConvFwd", "bwd_data": "SgrlOnednnConvBwdData",
             "bwd_weights": "SgrlOnednnConvBwdWeights"}


def build(quiet: bool = False) -> Path:
    """Compiles ``SOURCE`` into ``LIBRARY`` against this environment's oneDNN and jaxlib.

    Raises:
      RuntimeError: naming what is missing (the compiler, oneDNN's headers) and the fix.
    """
    prefix = Path(sys.prefix)
    if not (prefix / "include" / "oneapi" / "dnnl" / "dnnl.hpp").exists():
        raise RuntimeError(f"oneDNN headers not found under {prefix / 'include'}: "
                           "pip install onednn-devel-cpu-gomp (Linux x86-64)")
    cmd = ["g++", "-O2", "-std=c++17", "-shared", "-fPIC", "-w", "-o", str(LIBRARY),
           str(SOURCE), f"-I{jax.ffi.include_dir()}", f"-I{prefix / 'include'}",
           f"-L{prefix / 'lib'}", "-ldnnl", f"-Wl,-rpath,{prefix / 'lib'}"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError as e:
        raise RuntimeError("g++ not found: install a C++ compiler to build sgrl's oneDNN "
                           "convolutions (sgrl falls back to XLA's without them)") from e
    if out.returncode:
        raise RuntimeError(f"building {LIBRARY.name} failed:\n{out.stderr[-4000:]}")
    if not quiet:
        print(f"built {LIBRARY}")
    return LIBRARY


@functools.cache
def available() -> bool:
    """Whether the oneDNN convolutions can run: the library is built (and not older
    than its source), loads, and the default backend is the CPU."""
    if jax.default_backend() != "cpu" or not LIBRARY.exists():
        return False
    if LIBRARY.stat().st_mtime < SOURCE.stat().st_mtime:
        print(f"sgrl: {LIBRARY.name} is older than {SOURCE.name}; using XLA's convolutions "
              "(rebuild: python -m sgrl.onednn build)", file=sys.stderr)
        return False
    # OpenMP threads that sleep when a convolution ends, instead of spinning on the
    # cores that XLA's own threads need next (libgomp reads this once, when loaded).
    # With OMP_WAIT_POLICY=active the spinning slowed even an XLA-only update in the
    # same process 1.6–2 × (probes, docs/method.md). A user's setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")
    try:
        lib = ctypes.cdll.LoadLibrary(str(LIBRARY))
    except OSError as e:
        print(f"sgrl: cannot load {LIBRARY}: {e}; using XLA's convolutions", file=sys.stderr)
        return False
    for name, symbol in _HANDLERS.items():
        jax.ffi.register_ffi_target(f"sgrl_onednn_conv_{name}",
                                    jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return True


def _call(name: str, out: jax.ShapeDtypeStruct, a: jax.Array, b: jax.Array,
          bf16_math: bool) -> jax.Array:
    if not available():
        raise RuntimeError("sgrl's oneDNN convolutions are not built: python -m sgrl.onednn "
                           "build (or use encoder impl 'seed')")
    y = jax.ffi.ffi_call(f"sgrl_onednn_conv_{name}", out, vmap_method="sequential")(
        a, b, bf16_math=np.int64(bf16_math))
    # An FFI result carries no manual-axis type. Inside shard_map it would count as
    # invariant over the seed axis, and autodiff would psum its cotangent over seeds.
    return vary_like(y, a, b)


def vary_like(y: jax.Array, *xs: jax.Array) -> jax.Array:
    """``y`` marked as varying over every manual mesh axis (shard_map) that ``xs`` vary over."""
    missing = set().union(*(_varying(x) for x in xs)) - _varying(y)
    return jax.lax.pcast(y, tuple(sorted(missing)), to="varying") if missing else y


def _varying(x: jax.Array) -> frozenset:
    aval = jax.typeof(x)
    mat = getattr(aval, "mat", None)  # jax 0.10: a ManualAxisType; earlier jax: aval.vma
    return frozenset(mat.varying if mat is not None else getattr(aval, "vma", ()))


def conv(x: jax.Array, kernel: jax.Array, bf16_math: bool = False) -> jax.Array:
    """SAME stride-1 convolution, f32[B, H, W, C] * f32[kh, kw, C, F] → f32[B, H, W, F].

    ``bf16_math``: products in bf16 (AMX), accumulation in f32. bf16 inputs also work.
    Not differentiable by itself: ``sgrl.networks.dnn_conv`` adds the VJP.
    """
    return _call("fwd", jax.ShapeDtypeStruct((*x.shape[:3], kernel.shape[3]), x.dtype),
                 x, kernel, bf16_math)


def conv_input_grad(dy: jax.Array, kernel: jax.Array, bf16_math: bool = False) -> jax.Array:
    """∂/∂x of ``conv`` for the output cotangent dy: f32[B, H, W, F] → f32[B, H, W, C]."""
    return _call("bwd_data", jax.ShapeDtypeStruct((*dy.shape[:3], kernel.shape[2]), dy.dtype),
                 dy, kernel, bf16_math)


def conv_kernel_grad(x: jax.Array, dy: jax.Array, kernel_shape: tuple[int, ...],
                     bf16_math: bool = False) -> jax.Array:
    """∂/∂kernel of ``conv``: Σ over batch and positions, f32[kh, kw, C, F]."""
    return _call("bwd_weights", jax.ShapeDtypeStruct(tuple(kernel_shape), np.float32),
                 x, dy, bf16_math)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["build"]:
        print("usage: python -m sgrl.onednn build [--optional]", file=sys.stderr)
        return 2
    try:
        build()
    except RuntimeError as e:
        # --optional (the Makefile): a missing toolchain is not an error, sgrl falls back.
        print(f"sgrl.onednn: {e}", file=sys.stderr)
        return 0 if "--optional" in argv else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
