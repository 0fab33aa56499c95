"""S ViZDoom environments, one per seed, stepped in lockstep by one jitted, vmapped `act`.

The host loops over environments only; acting for all seeds is one call. Each
environment draws its episode seeds from its own `np.random.SeedSequence`, so seed
i's episodes do not depend on how many seeds run beside it. The episode in
progress is described by (episode seed, actions so far): ViZDoom is
deterministic given both, so `restore` rebuilds it exactly after a restart.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

EnvFn = Callable[[], Any]
MAX_RESTARTS = 3  # consecutive engine failures of one call before the run gives up
log = logging.getLogger(__name__)


class EngineFailure(RuntimeError):
    """An engine kept failing after MAX_RESTARTS restarts."""


class Watchdog:
    """Kills an engine that does not answer within `timeout` seconds.

    A hung ViZDoom process blocks `make_action` forever; killing it turns the hang into
    the engine error that `EnvGroup` already recovers from. One daemon thread per group
    polls a deadline, so arming costs two attribute writes per call.
    """

    def __init__(self, timeout: float):
        self.timeout = timeout
        self.deadline: float | None = None
        self.env = None
        self.fired = 0
        threading.Thread(target=self._watch, daemon=True).start()

    def arm(self, env) -> None:
        self.env, self.deadline = env, time.monotonic() + self.timeout

    def disarm(self) -> None:
        self.deadline = None

    def _watch(self) -> None:
        while True:
            time.sleep(min(1.0, self.timeout / 4))
            deadline, env = self.deadline, self.env
            if deadline is None or time.monotonic() < deadline:
                continue
            pid = env.engine_pid() if hasattr(env, "engine_pid") else None
            if pid is not None:
                log.warning("ViZDoom engine (pid %d) did not answer for %.0f s; killing it",
                            pid, self.timeout)
                self.fired += 1
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            self.deadline = None


class EnvGroup:
    """One environment per seed with episode bookkeeping.

    Args:
      env_fn: builds one environment (a `sgrl.envs.DoomEnv`).
      seeds: the run seed of each environment; `purpose` separates train from eval streams.
      engine_timeout: seconds an engine may take to answer one call before it is killed
        and restarted (a hang); None disables the watchdog.
    """

    def __init__(self, env_fn: EnvFn, seeds: list[int], purpose: int,
                 engine_timeout: float | None = 60.0):
        self.env_fn = env_fn
        self.watchdog = Watchdog(engine_timeout) if engine_timeout else None
        self.envs = [env_fn() for _ in seeds]
        self.seed_seqs = [np.random.SeedSequence([int(s), purpose]) for s in seeds]
        self.rngs = [np.random.default_rng(ss) for ss in self.seed_seqs]
        S = len(seeds)
        self.obs = np.zeros((S, *self.envs[0].observation_space.shape), np.uint8)
        self.episode_seed = np.zeros(S, np.int64)
        self.actions: list[list[int]] = [[] for _ in range(S)]
        self.returns = np.zeros(S, np.float64)
        self.restarts = np.zeros(S, np.int64)

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, i: int, episode_seed: int | None = None) -> None:
        """Starts environment i's next episode (from its seed stream unless given)."""
        if episode_seed is None:
            episode_seed = int(self.rngs[i].integers(2**31 - 1))
        self.episode_seed[i] = episode_seed
        self.actions[i] = []
        self.returns[i] = 0.0
        self.obs[i], _ = self._guarded(i, lambda: self.envs[i].reset(seed=episode_seed))

    def _guarded(self, i: int, call: Callable[[], Any]) -> Any:
        """Runs `call` on environment i; if its engine dies, restarts it and redoes the call.

        The episode in progress is redone from its seed and the actions taken so far
        (ViZDoom is deterministic given both), so the restart changes nothing the
        learner sees; it is counted in `restarts` and logged.
        """
        from sgrl.envs import ENGINE_ERRORS

        for attempt in range(MAX_RESTARTS + 1):
            try:
                if self.watchdog is not None:
                    self.watchdog.arm(self.envs[i])
                if attempt:
                    self._rebuild(i)
                return call()
            except ENGINE_ERRORS as e:
                if attempt == MAX_RESTARTS:
                    raise EngineFailure(
                        f"the ViZDoom engine of environment {i} failed {attempt + 1} times in "
                        f"a row ({type(e).__name__}: {e}); the run stops here and resumes from "
                        "its last checkpoint when started again") from e
                self.restarts[i] += 1
                log.warning("ViZDoom engine of environment %d failed (%s: %s); restarting it "
                            "and redoing episode seed %d from its %d actions", i,
                            type(e).__name__, e, self.episode_seed[i], len(self.actions[i]))
            finally:
                if self.watchdog is not None:
                    self.watchdog.disarm()
        raise AssertionError("unreachable")

    def _rebuild(self, i: int) -> None:
        """A fresh engine for environment i, back where the episode in progress was."""
        try:
            self.envs[i].close()
        except Exception:  # the old engine is gone; closing it may fail in any way
            pass
        self.envs[i] = self.env_fn()
        self._replay(i, int(self.episode_seed[i]), self.actions[i])

    def reset_all(self) -> None:
        for i in range(len(self)):
            self.reset(i)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None):
        """Steps every active environment once.

        Args:
          actions: i32[S]; active: bool[S] or None (all).

        Returns:
          (next_obs u8[S,...], reward f32[S], terminated bool[S], truncated bool[S],
          episode_return f64[S] — the finished episode's return where it ended, else 0).
          Inactive environments report zeros and do not move.
        """
        S = len(self)
        active = np.ones(S, bool) if active is None else active
        next_obs = self.obs.copy()
        reward = np.zeros(S, np.float32)
        term, trunc = np.zeros(S, bool), np.zeros(S, bool)
        finished = np.zeros(S, np.float64)
        for i in np.flatnonzero(active):
            a = int(actions[i])
            next_obs[i], r, term[i], trunc[i], _ = self._guarded(
                i, lambda i=i, a=a: self.envs[i].step(a))
            reward[i] = r
            self.actions[i].append(a)
            self.returns[i] += r
            finished[i] = self.returns[i]
        self.obs = next_obs.copy()
        return next_obs, reward, term, trunc, np.where(term | trunc, finished, 0.0)

    # --------------------------------------------------------------- resume
    def host_state(self) -> dict[str, Any]:
        """JSON-able state: RNG streams and the episodes in progress."""
        return {
            "rng": [r.bit_generator.state for r in self.rngs],
            "episode_seed": self.episode_seed.tolist(),
            "actions": [list(a) for a in self.actions],
            "restarts": self.restarts.tolist(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Puts every environment back where `host_state` saw it, by replaying its actions."""
        for i, (rng_state, seed, actions) in enumerate(
                zip(state["rng"], state["episode_seed"], state["actions"], strict=True)):
            self.rngs[i].bit_generator.state = rng_state
            self.replay_episode(i, int(seed), actions)
        self.restarts[:] = state["restarts"]

    def replay_episode(self, i: int, seed: int, actions: list[int]) -> None:
        """Re-runs environment i's episode from its seed through `actions` (engine-guarded)."""
        actions = [int(a) for a in actions]
        self._guarded(i, lambda: self._replay(i, seed, actions))

    def _replay(self, i: int, seed: int, actions: list[int]) -> None:
        """The one way an episode in progress is rebuilt: reset to `seed`, redo `actions`."""
        actions = list(actions)  # may be self.actions[i], which is rebuilt below
        self.episode_seed[i] = seed
        self.actions[i], self.returns[i] = [], 0.0
        self.obs[i], _ = self.envs[i].reset(seed=seed)
        for a in actions:
            self.obs[i], r, term, trunc, _ = self.envs[i].step(int(a))
            self.actions[i].append(int(a))
            self.returns[i] += r
            if term or trunc:
                raise RuntimeError(
                    f"replaying episode seed {seed} of environment {i} ended early: the "
                    "engine is not deterministic here; the run cannot resume exactly")

    def close(self) -> None:
        for env in self.envs:
            env.close()
