"""End-to-end `smoke` runs of the real trainer: outputs, exact resume after SIGKILL, seeds.

Each run is a subprocess of `python -m experiments.exp`, as a user starts it. They
are few and small (2 epochs of 24 steps, timeout 60 tics), but real: the ViZDoom
engine, jit-compiled updates and orbax checkpoints on disk.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sgrl.logs import deterministic_fields, read_metrics

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def exp(args: list[str]) -> subprocess.Popen:
    # A session of its own, so that a kill can take the engine processes with it, as a
    # machine that dies does (an orphaned engine would also hold the output pipe open).
    return subprocess.Popen([sys.executable, "-m", "experiments.exp", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def run_exp(args: list[str]) -> str:
    proc = exp(args)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out
    return out


def smoke(run_dir: Path, expert_file: Path, *extra: str) -> list[str]:
    return ["smoke", "--agent", "ours", "--expert", str(expert_file), "--run-dir", str(run_dir),
            *extra]


def det(path: Path) -> list[dict]:
    return [deterministic_fields(m) for m in read_metrics(path / "metrics.jsonl")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, expert_file) -> Path:
    """An uninterrupted 2-seed, 3-epoch `ours` run: the baseline of the tests below."""
    run = tmp_path_factory.mktemp("runs") / "ours"
    run_exp(smoke(run, expert_file, "--seeds", "2", "--epochs", "3"))
    return run


@pytest.mark.parametrize("agent", ["ours", "dqn"])
def test_smoke_run_writes_every_output(agent, reference, tmp_path, expert_file):
    if agent == "ours":
        run = reference
    else:
        run = tmp_path / "dqn"
        run_exp(["smoke", "--agent", "dqn", "--seeds", "2", "--run-dir", str(run)])
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["agent"] == agent and cfg["lr"] == 1e-3 and cfg["target_period"] == 10
    lines = read_metrics(run / "metrics.jsonl")
    assert [(m["epoch"], m["seed"]) for m in lines] == [
        (e, s) for e in range(cfg["epochs"]) for s in (0, 1)]
    for key in ("env_steps", "updates", "eval_return_mean", "eval_return_std", "eval_episodes",
                "train_episode_returns", "td_loss", "tpg_loss", "q_mean", "epsilon",
                "guidance_mean", "wall_time", "env_steps_per_s", "updates_per_s"):
        assert key in lines[-1], key
    assert lines[-1]["env_steps"] == cfg["epochs"] * cfg["steps_per_epoch"]
    assert lines[-1]["updates"] > 0 and np.isfinite(lines[-1]["td_loss"])
    assert (lines[-1]["tpg_loss"] != 0) == (agent == "ours")
    assert (lines[-1]["guidance_mean"] != 0) == (agent == "ours")
    assert lines[2]["epoch"] == 1 and lines[2]["epsilon"] == pytest.approx(0.95)
    assert (run / "curves.png").stat().st_size > 1000
    assert list((run / "tb").glob("seed_*/events.out.tfevents.*"))
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())


def test_sigkill_at_random_moments_then_resume_gives_identical_metrics(reference, tmp_path,
                                                                       expert_file):
    """Two SIGKILLs at random moments within an epoch (the first after epoch 0's
    checkpoint, the second after epoch 1's), then a resume.

    The kills are placed after a checkpoint, not at a random time since the start: a
    faster update let the whole run finish inside a 0.5–6 s window.
    Each kill waits a random fraction (up to half) of the reference run's epoch time,
    measured on this machine, not a fixed second: a faster update let epoch 2 finish
    inside a 1 s window on CI. A run that finished anyway (a stalled
    host) is tried again in a fresh directory, at most three times.
    """
    epoch_s = min(m["epoch_time"] for m in read_metrics(reference / "metrics.jsonl")
                  if m["epoch"] > 0)  # (epoch 0 holds the compilation)
    rng = np.random.default_rng(7)
    for attempt in range(3):
        run = tmp_path / f"killed{attempt}"
        args = smoke(run, expert_file, "--seeds", "2", "--epochs", "3")
        for wait_for in ("checkpoints/24", "checkpoints/48"):
            proc = exp(args)
            deadline = time.time() + 300
            marker = run / wait_for
            while time.time() < deadline and not marker.exists():
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.5 * epoch_s))
            os.killpg(proc.pid, signal.SIGKILL)  # the engines die with it, as on a dead machine
            proc.communicate(timeout=60)
            assert proc.returncode == -signal.SIGKILL
        if len(read_metrics(run / "metrics.jsonl")) < 6:
            break
    assert len(read_metrics(run / "metrics.jsonl")) < 6, "killed too late to test resume"
    run_exp(args)
    assert det(run) == det(reference)


def test_sigterm_checkpoints_and_resumes(reference, tmp_path, expert_file):
    """SIGTERM to the trainer alone, as a scheduler sends it. Ctrl-C (SIGINT to the whole
    process group, the engines included) is the envs-per-seed test's interruption."""
    run = tmp_path / "interrupted"
    proc = exp(smoke(run, expert_file, "--seeds", "2", "--epochs", "3"))
    deadline = time.time() + 300
    while time.time() < deadline and not read_metrics(run / "metrics.jsonl"):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert "checkpoint saved" in out
    run_exp(smoke(run, expert_file, "--seeds", "2", "--epochs", "3"))
    assert det(run) == det(reference)


def test_seed_zero_of_a_sweep_is_the_single_seed_run(reference, tmp_path, expert_file):
    """Seed i of an S-seed run is the run with seed i: same episodes, same exploration.

    The vmapped update is a different XLA program from the single-seed one, so floats
    agree to rounding, not bit for bit; discrete outcomes (returns, episodes) agree
    exactly over this run (docs/training.md, "Seeds").
    """
    run = tmp_path / "solo"
    run_exp(smoke(run, expert_file, "--seeds", "1", "--epochs", "3"))
    solo = det(run)
    swept = [m for m in det(reference) if m["seed"] == 0]
    assert len(solo) == len(swept) == 3
    for a, b in zip(solo, swept, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], float):
                assert a[key] == pytest.approx(b[key], rel=1e-3, abs=1e-4), key
            else:
                assert a[key] == b[key], key
    seed1 = [m for m in det(reference) if m["seed"] == 1]
    assert [m["train_episode_returns"] for m in seed1] != [m["train_episode_returns"]
                                                           for m in swept] or \
        [m["td_loss"] for m in seed1] != [m["td_loss"] for m in swept]


def test_a_run_directory_of_another_config_is_refused(reference, expert_file):
    before = {p: p.read_bytes() for p in reference.rglob("*") if p.is_file()}
    proc = exp(smoke(reference, expert_file, "--seeds", "2", "--epochs", "3", "--lr", "0.01"))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "holds another run" in out and "lr" in out
    assert {p: p.read_bytes() for p in reference.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("fault", ["crash", "hang"])
def test_a_failed_engine_is_restarted_and_changes_nothing_else(fault, reference, tmp_path,
                                                               expert_file):
    """A killed engine (crash) or a stopped one (hang, caught by the watchdog) is restarted."""
    import psutil

    run = tmp_path / fault
    proc = exp(smoke(run, expert_file, "--seeds", "2", "--epochs", "3",
                     "--engine-timeout", "5"))
    deadline = time.time() + 300
    while time.time() < deadline and not (run / "checkpoints" / "24").exists():
        time.sleep(0.05)
    # The first engine started is seed 0's training environment.
    engines = sorted((p for p in psutil.Process(proc.pid).children(recursive=True)
                      if "vizdoom" in p.name()), key=lambda p: p.create_time())
    engines[0].kill() if fault == "crash" else engines[0].suspend()
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out
    assert "restarting it and redoing episode seed" in out
    assert ("did not answer for 5 s" in out) == (fault == "hang")
    lines, ref = det(run), det(reference)
    assert [m["env_restarts"] for m in lines if m["epoch"] == 2] == [1, 0]
    strip = lambda ms: [{k: v for k, v in m.items() if k != "env_restarts"} for m in ms]  # noqa: E731
    assert strip(lines) == strip(ref)


def test_envs_per_seed_gathers_the_same_step_counts_and_resumes_exactly(tmp_path,
                                                                         expert_file):
    """`--envs-per-seed 2`: two replay streams per seed; a Ctrl-C and resume changes nothing."""
    from sgrl import selfteach
    from sgrl.runs import load_replay, load_trained

    args = lambda run: smoke(run, expert_file, "--seeds", "2", "--epochs", "2",  # noqa: E731
                             "--envs-per-seed", "2")
    full = tmp_path / "full"
    run_exp(args(full))
    run = tmp_path / "interrupted"
    proc = exp(args(run))
    deadline = time.time() + 300
    while time.time() < deadline and not read_metrics(run / "metrics.jsonl"):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C does: the engines get it too
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "checkpoint saved" in out, out
    run_exp(args(run))
    assert det(run) == det(full)
    lines = read_metrics(full / "metrics.jsonl")
    # Steps count both environments: 24 per epoch and seed, as with one. Updates come
    # two per lockstep step (update_every 1) once a seed's two streams hold a batch (8);
    # after step t (2 per lockstep) they hold t − 2: each stream's newest transition
    # waits for the next act's guidance reward (sgrl.actors.Actor).
    assert [m["env_steps"] for m in lines] == [24, 24, 48, 48]
    assert lines[-1]["updates"] == sum(2 for t in range(2, 49, 2) if t - 2 >= 8)
    assert np.isfinite(lines[-1]["td_loss"]) and lines[-1]["guidance_mean"] != 0
    # Self-teaching reads both streams of each seed from the checkpoint.
    trained = load_trained(full)
    states = selfteach.last_states(load_replay(full, trained), 100, streams=2)
    # Every stored transition's state: 48 steps per seed, less each stream's newest,
    # held at the checkpoint for its guidance reward.
    assert states.shape[:2] == (2, 46)


def test_the_best_models_memory_is_encoded_by_the_best_encoder(reference):
    """Evaluating a seed's best model needs φ_best over the expert frames, not the cache of
    the latest parameters (another encoder's keys: issue 6's first Table 1 for `ours`)."""
    import jax

    from sgrl import learner as L
    from sgrl.runs import load_trained

    trained = load_trained(reference)
    # The encoder the refresh runs (oneDNN's bf16 products where built: sgrl.kernels).
    enc = L.encoder(trained.lcfg, "refresh")
    frames = np.asarray(trained.memory.frames)
    for i in range(trained.cfg.seeds):
        best = jax.tree.map(lambda x, i=i: x[i], trained.best_params)
        want = np.asarray(enc.apply(best["encoder"], frames))
        np.testing.assert_allclose(trained.best_memory.cache[i], want, rtol=1e-4, atol=1e-4)
        # The latest cache is φ at the last epoch's start (memory_refresh 0): the best
        # model's own only if its epoch ended there.
        at_last_refresh = trained.best_epoch[i] == trained.cfg.epochs - 2
        assert np.allclose(trained.memory.cache[i], want, rtol=1e-3, atol=1e-3) == \
            at_last_refresh
    np.testing.assert_array_equal(trained.best_memory.mask, trained.memory.mask)


def test_a_checkpoint_from_before_envs_per_seed_resumes_exactly(reference, tmp_path,
                                                                 expert_file):
    """A run written by an older sgrl (no `envs_per_seed` in config.json, the
    pending guidance state as [S, H]) is resumed exactly: the reference run's copy, its
    last checkpoint dropped and the one after epoch 1 rewritten in the old format."""
    import shutil

    run = tmp_path / "old"
    shutil.copytree(reference, run)
    shutil.rmtree(run / "checkpoints" / "72")
    cfg = json.loads((run / "config.json").read_text())
    cfg["run_dir"] = str(run)  # (the copy's own directory)
    del cfg["envs_per_seed"]
    (run / "config.json").write_text(json.dumps(cfg))
    meta = run / "checkpoints" / "48" / "host" / "metadata"
    host = json.loads(meta.read_text())
    for record in host["processes"]:
        assert record["prev_phi"] is not None  # (ours: a guidance reward is pending)
        record["prev_phi"] = [row[0] for row in record["prev_phi"]]  # [S, 1, H] -> [S, H]
        record["prev_g"] = [row[0] for row in record["prev_g"]]
    meta.write_text(json.dumps(host))
    run_exp(smoke(run, expert_file, "--seeds", "2", "--epochs", "3"))
    assert det(run) == det(reference)
