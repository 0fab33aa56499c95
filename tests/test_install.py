"""`pip install` builds the native kernels (setup.py), or succeeds without them."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from sgrl.kernels import native

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = "sgrl/kernels/_native/libsgrl_kernels.so"
BUILDS_HERE = sys.platform == "linux" and shutil.which("g++") is not None


@pytest.mark.skipif(not BUILDS_HERE or shutil.which("readelf") is None,
                    reason="the kernels build on Linux with g++ (readelf reads them)")
def test_the_installed_library_records_no_build_path_and_loads():
    # The make target installs with pip, whose build environment is deleted afterwards:
    # a path to its oneDNN in the library would dangle. native loads the installed one.
    dynamic = subprocess.run(["readelf", "-d", str(native.LIBRARY)], capture_output=True,
                             text=True, check=True).stdout
    assert "libdnnl.so.3" in dynamic
    assert "RPATH" not in dynamic and "RUNPATH" not in dynamic, dynamic
    assert native.available()
    assert native.status().startswith("sgrl.kernels: native kernels loaded from")


@pytest.mark.slow
def test_without_a_compiler_the_install_succeeds_without_the_kernels(tmp_path):
    # A wheel built the way pip builds one (isolated, from the sources alone), with a
    # compiler that always fails: the build goes on, says so, and ships no library.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "runs", "data", "results", "build", "_vizdoom*", "*.so",
        "__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache"))
    env = {**os.environ, "CC": "false", "CXX": "false", "LDSHARED": "false",
           "LDCXXSHARED": "false"}
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "-w",
                          str(tmp_path / "dist"), str(src)], capture_output=True, text=True,
                         env=env, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    log = out.stdout + out.stderr
    assert 'building extension "sgrl.kernels._native.libsgrl_kernels" failed' in log, log[-3000:]
    (wheel,) = (tmp_path / "dist").glob("sgrl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "sgrl/kernels/native.py" in names and LIBRARY not in names
