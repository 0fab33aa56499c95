"""Seeds sharded over devices (a `seed` mesh) and over processes (jax.distributed).

Real runs, in subprocesses: XLA's CPU backend shows four devices with
`--xla_force_host_platform_device_count=4`, and two processes meet over loopback
as two hosts would. The sharded run is the same run as the one-device run; only
float rounding differs (different XLA programs, as with the seed vmap;
docs/training.md, "Seeds").
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from sgrl import parallel
from sgrl.config import ConfigError
from sgrl.logs import deterministic_fields, read_metrics

ROOT = Path(__file__).resolve().parents[1]
# Added to the suite's own XLA_FLAGS (tests/conftest.py), not in their place.
FOUR_DEVICES = {"XLA_FLAGS": " ".join([os.environ.get("XLA_FLAGS", ""),
                                       "--xla_force_host_platform_device_count=4"]).strip()}
# The guidance reward is a cosine between consecutive states' φ difference and g; for
# nearly equal frames it amplifies rounding, so its epoch mean (and the TPG loss that
# uses it) agrees to a few percent, the rest to 1e-3. The total loss is td + tpg, so it
# carries the TPG loss's deviation (1.2e-3 measured once the first layer ran on the
# space-to-depth grid).
LOOSE = {"guidance_mean": 5e-2, "tpg_loss": 5e-2, "loss": 5e-3}

# Trains in this process and prints, as JSON, how the returned parameters are sharded.
TRAIN_AND_REPORT = """
import json, sys
import jax
from experiments.exp import parse
from sgrl.train import train
params, _ = train(parse(sys.argv[1:]))
leaves = jax.tree.leaves(params)
print("SHARDING " + json.dumps({
    "specs": sorted({str(x.sharding.spec) for x in leaves}),
    "devices": sorted({len(x.sharding.device_set) for x in leaves}),
    "shard_rows": sorted({s.data.shape[0] for x in leaves for s in x.addressable_shards}),
}))
"""


def smoke(run_dir: Path, expert: Path, *extra: str) -> list[str]:
    return ["smoke", "--agent", "ours", "--expert", str(expert), "--run-dir", str(run_dir),
            *extra]


def python(args: list[str], env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env={**os.environ, **(env or {})},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, **kw)


def finish(proc: subprocess.Popen, timeout: float = 600) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out
    return out


def sharded_train(args: list[str], env: dict[str, str]) -> dict:
    out = finish(python(["-c", TRAIN_AND_REPORT, *args], env))
    return json.loads(out.split("SHARDING ", 1)[1].splitlines()[0])


def det(run: Path, seeds=None) -> list[dict]:
    return [deterministic_fields(m) for m in read_metrics(run / "metrics.jsonl")
            if seeds is None or m["seed"] in seeds]


def assert_same_run(a: list[dict], b: list[dict]) -> None:
    """Every field equal (floats to LOOSE or 1e-3); a failure lists every mismatch."""
    assert len(a) == len(b) and a
    bad = []
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            if isinstance(x[key], float):
                same = x[key] == pytest.approx(y[key], rel=LOOSE.get(key, 1e-3), abs=1e-4)
            else:
                same = x[key] == y[key]
            if not same:
                bad.append((x["seed"], x["epoch"], key, x[key], y[key]))
    assert not bad, bad


@pytest.fixture(scope="module")
def one_device(tmp_path_factory, expert_file) -> Path:
    """The 4-seed smoke run on one CPU device: the reference of the sharded runs."""
    run = tmp_path_factory.mktemp("mesh") / "one"
    report = sharded_train(smoke(run, expert_file, "--seeds", "4", "--devices", "1"),
                           FOUR_DEVICES)
    assert report["devices"] == [1] and report["shard_rows"] == [4]
    return run


# ------------------------------------------------------------------- fast checks
def test_device_choice_and_refusals():
    assert parallel.choose_devices(3) == 1  # one device here
    with pytest.raises(parallel.MeshError, match="--devices 2 exceeds the 1 device"):
        parallel.choose_devices(4, 2)
    # A ConfigError, so the CLI exits with status 2 (checked end to end below).
    assert issubclass(parallel.MeshError, ConfigError)


@pytest.mark.slow
def test_seeds_that_do_not_divide_the_devices_are_refused(tmp_path, expert_file):
    run = tmp_path / "refused"
    proc = python(["-m", "experiments.exp", *smoke(run, expert_file, "--seeds", "3",
                                                   "--devices", "4")], FOUR_DEVICES)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 2, out
    assert "--seeds 3 is not a multiple of --devices 4" in out and "pass --devices 3" in out
    assert not run.exists()  # refused before anything was written
    out = finish(python(["-c", "from sgrl import parallel; print('AUTO', "
                         "[parallel.choose_devices(s) for s in (1, 2, 3, 4, 6, 8)])"],
                        FOUR_DEVICES))
    assert "AUTO [1, 2, 3, 4, 3, 4]" in out


# --------------------------------------------------------------- sharded runs
@pytest.mark.slow
def test_four_seeds_on_four_devices_are_sharded_and_equal_one_device(one_device, tmp_path,
                                                                     expert_file):
    run = tmp_path / "four"
    report = sharded_train(smoke(run, expert_file, "--seeds", "4", "--devices", "4"),
                           FOUR_DEVICES)
    # Every parameter is split over the four devices along its seed axis, one seed each.
    assert report["devices"] == [4] and report["shard_rows"] == [1]
    assert all(spec.startswith("P('seed'") for spec in report["specs"])
    assert_same_run(det(run), det(one_device))


@pytest.mark.slow
def test_two_processes_with_jax_distributed_train_two_seeds_together(one_device, tmp_path,
                                                                    expert_file):
    """Two processes on loopback, one seed each: the run of seeds 0 and 1.

    The run stops after epoch 1 and is resumed by the same two commands for epoch 2,
    which reads the multi-host checkpoint (each process its own replay shard and host
    record); the result is still the one-process sweep's run.
    """
    from sgrl.runs import load_trained

    run = tmp_path / "two"
    for epochs in ("1", "2"):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = {"JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}", "JAX_NUM_PROCESSES": "2"}
        args = ["-m", "experiments.exp", *smoke(run, expert_file, "--seeds", "2",
                                                "--epochs", epochs)]
        procs = [python(args, {**env, "JAX_PROCESS_ID": str(i)}) for i in range(2)]
        outs = [finish(p) for p in procs]
        assert "in 2 processes (this is process 0, seeds 0..0)" in outs[0]
        assert "in 2 processes (this is process 1, seeds 1..1)" in outs[1]
    assert "resuming at step 24" in outs[0]
    # One file of all seeds, written by process 0; the same run as seeds 0, 1 of the
    # one-process sweep.
    assert_same_run(det(run), det(one_device, seeds={0, 1}))
    trained = load_trained(run)  # the multi-host checkpoint, read by one process
    assert trained.best_return.shape == (2,) and trained.step == 48
