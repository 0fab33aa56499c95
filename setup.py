"""Builds sgrl's native kernels (sgrl/kernels/_native/) as part of ``pip install``.

Everything else about the package is in pyproject.toml. The kernels are one shared
library of XLA FFI handlers, loaded by ``sgrl.kernels.native`` with ctypes (not a
Python extension module, hence its plain file name). They compile against jaxlib's
FFI headers and link oneDNN (``onednn-devel-cpu-gomp``), both build requirements in
pyproject.toml. The library records no path to the build environment's oneDNN
(pip builds in a temporary one); at run time ``sgrl.kernels.native`` loads the
installed ``libdnnl.so.3`` first.

The extension is optional: where it cannot build (no C++ compiler, not Linux x86-64)
the install succeeds, the build log says why (``pip install -v``; the Makefile prints
``python -m sgrl.kernels``'s one line after installing), and sgrl runs on XLA.
"""

import importlib.metadata
import importlib.util
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.errors import CompileError

NATIVE = "sgrl/kernels/_native"


class BuildKernels(build_ext):
    """``build_ext`` that finds jaxlib's and oneDNN's files in the build environment."""

    def build_extension(self, ext):
        if not (sys.platform == "linux" and importlib.util.find_spec("jaxlib")):
            raise CompileError("sgrl's native kernels build on Linux x86-64 with jaxlib only")
        import jaxlib

        ext.include_dirs.append(str(Path(jaxlib.__file__).parent / "include"))
        try:
            onednn = importlib.metadata.distribution("onednn-devel-cpu-gomp")
        except importlib.metadata.PackageNotFoundError:
            raise CompileError("onednn-devel-cpu-gomp is not installed (it exists for "
                               "Linux x86-64 only)") from None
        header = next((f for f in onednn.files or () if f.name == "dnnl.hpp"
                       and "oneapi" in f.parts), None)
        if header is None:  # (a StopIteration here would escape `optional` and fail pip)
            raise CompileError(f"onednn-devel-cpu-gomp {onednn.version} has no oneapi/dnnl.hpp")
        include = Path(onednn.locate_file(header)).resolve().parents[2]
        ext.include_dirs.append(str(include))
        ext.library_dirs.append(str(include.parent / "lib"))
        super().build_extension(ext)

    def get_ext_filename(self, fullname):
        # libsgrl_kernels.so, not libsgrl_kernels.cpython-311-x86_64-linux-gnu.so:
        # ctypes loads it, the interpreter never imports it.
        return str(Path(*fullname.split("."))) + ".so"


setup(
    ext_modules=[Extension(
        "sgrl.kernels._native.libsgrl_kernels",
        sources=[f"{NATIVE}/onednn_conv.cc", f"{NATIVE}/pool.cc", f"{NATIVE}/topk.cc"],
        depends=[f"{NATIVE}/worker.h"],
        language="c++",
        # -fopenmp links the system's GNU OpenMP, the runtime of oneDNN's gomp build,
        # so the pools and the convolutions share one thread team.
        # -g0: no debug information (Python's own CFLAGS ask for -g; 11 × the size).
        extra_compile_args=["-O3", "-g0", "-std=c++17", "-fopenmp", "-w"],
        extra_link_args=["-fopenmp"],
        libraries=["dnnl"],
        optional=True,
    )],
    cmdclass={"build_ext": BuildKernels},
)
