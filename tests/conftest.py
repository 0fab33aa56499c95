import os
from pathlib import Path

# The suite compiles every XLA program with LLVM at -O0, here and in every subprocess
# (they inherit the environment): the same HLO programs and the same arithmetic (XLA's
# CPU backend has no fast-math either way), compiled faster. Two test_learner tests (11
# cases, one core) took 330 s at the default level and 125 s at -O0. A test checks what
# a program computes, not how fast: speed is `make bench`'s job, and `make exp` and the
# study compile at the default level.
os.environ["XLA_FLAGS"] = " ".join(
    [os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]).strip()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads it when it starts)
import pytest  # noqa: E402

# Catch a reused PRNG key anywhere in the suite (STYLE.md: no hidden RNG).
jax.config.update("jax_debug_key_reuse", True)


@pytest.fixture(scope="session", autouse=True)
def _one_compilation_cache_for_the_subprocesses(tmp_path_factory):
    """The trainer and CLI runs that tests start as subprocesses share one persistent XLA
    compilation cache, fresh for each session: a 2-seed ours smoke run took 54 s with a
    cold cache and 26 s with a warm one, with identical metrics. The pytest process
    itself read its JAX settings at import and keeps compiling in memory (tests inspect
    freshly compiled executables).

    Under pytest-xdist (`make test` runs two workers) the workers share the cache too: it
    lives beside their own temporary directories, in the session's. An entry read while
    another process writes it fails to load, and JAX then warns and compiles it itself."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        cache = base.parent / "xla-cache"  # the session's directory, above popen-gw<i>
        cache.mkdir(exist_ok=True)
    else:
        cache = tmp_path_factory.mktemp("xla-cache")
    patch = pytest.MonkeyPatch()
    patch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
    patch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    yield
    patch.undo()


@pytest.fixture(autouse=True)
def _clear_chex_trace_counter():
    import chex

    chex.clear_trace_counter()
    yield


@pytest.fixture(scope="session")
def expert_file(tmp_path_factory) -> Path:
    """A small scripted-expert dataset of basic (timeout 60 tics, as the smoke preset)."""
    from sgrl import datasets, envs, experts

    path = tmp_path_factory.mktemp("data") / "basic-paper-scripted.npz"
    env = envs.make("basic", "paper", privileged=True, timeout=60)
    try:
        policy = experts.make_expert("scripted", env, seed=0)
        data = experts.collect(env, policy, task="basic", profile="paper", expert="scripted",
                               seed=0, max_episodes=50, max_pairs=300, progress=False)
    finally:
        env.close()
    datasets.save(path, data)
    return path
