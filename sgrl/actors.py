"""ViZDoom environments, k per seed, stepped in lockstep by one jitted, vmapped `act`.

Acting for all seeds is one call; the host steps the environments in parallel
threads. Each engine is its own process and ViZDoom releases the GIL while it
runs a tic, so threads give the parallelism of gymnasium's AsyncVectorEnv
without a second process per engine (measured: docs/scale.md). Each
environment draws its episode seeds from its own `np.random.SeedSequence` — seed
s, purpose p, stream j: `[s, p]` for j = 0, `[s, p, j]` after — so seed s's first
stream does not depend on how many seeds or streams run beside it. The episode in
progress is described by (episode seed, actions so far): ViZDoom is deterministic
given both, so `restore` rebuilds it exactly after a restart.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from sgrl import seeding
from sgrl.epoch import EpochStats, Timers

EnvFn = Callable[[], Any]
MAX_RESTARTS = 3  # consecutive engine failures of one call before the run gives up
log = logging.getLogger(__name__)


class EngineFailure(RuntimeError):
    """An engine kept failing after MAX_RESTARTS restarts."""


class Watchdog:
    """Kills an engine that does not answer within `timeout` seconds.

    A hung ViZDoom process blocks `make_action` forever; killing it turns the hang into
    the engine error that `EnvGroup` already recovers from. Each environment row arms
    its own deadline (rows step in parallel threads); one daemon thread per group polls
    them, so arming costs a dictionary write per call.
    """

    def __init__(self, timeout: float):
        self.timeout = timeout
        self.armed: dict[int, tuple[Any, float]] = {}  # row -> (env, deadline)
        self.fired = 0
        threading.Thread(target=self._watch, daemon=True).start()

    def arm(self, i: int, env) -> None:
        self.armed[i] = (env, time.monotonic() + self.timeout)

    def disarm(self, i: int) -> None:
        self.armed.pop(i, None)

    def _watch(self) -> None:
        while True:
            time.sleep(min(1.0, self.timeout / 4))
            now = time.monotonic()
            for i, entry in list(self.armed.items()):
                env, deadline = entry
                if now < deadline:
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
                if self.armed.get(i) is entry:  # (not re-armed meanwhile)
                    self.armed.pop(i, None)


class EnvGroup:
    """`streams` environments per seed with episode bookkeeping; row i = seed i // streams.

    Args:
      env_fn: builds one environment (a `sgrl.envs.DoomEnv`).
      seeds: the run seed of each environment; `purpose` separates train from eval streams.
      engine_timeout: seconds an engine may take to answer one call before it is killed
        and restarted (a hang); None disables the watchdog.
      streams: environments per seed (rows `s * streams + j`).
      workers: threads that step the rows (default: one per row; 1 steps them in turn,
        with the same results).
    """

    def __init__(self, env_fn: EnvFn, seeds: list[int], purpose: int,
                 engine_timeout: float | None = 60.0, streams: int = 1,
                 workers: int | None = None):
        self.env_fn = env_fn
        self.streams = streams
        self.watchdog = Watchdog(engine_timeout) if engine_timeout else None
        self.seed_seqs = [seeding.sequence(s, purpose, *([j] if j else []))
                          for s in seeds for j in range(streams)]
        R = len(self.seed_seqs)
        workers = R if workers is None else workers
        self.pool = ThreadPoolExecutor(workers, "sgrl-env") if workers > 1 else None
        self.envs = [env_fn() for _ in range(R)]  # (in turn: engine start-up is not hot)
        self.rngs = [np.random.default_rng(ss) for ss in self.seed_seqs]
        self.obs = np.zeros((R, *self.envs[0].observation_space.shape), np.uint8)
        self.episode_seed = np.zeros(R, np.int64)
        self.actions: list[list[int]] = [[] for _ in range(R)]
        self.returns = np.zeros(R, np.float64)
        self.restarts = np.zeros(R, np.int64)

    def __len__(self) -> int:
        return len(self.envs)

    def _map(self, fn: Callable[[int], Any], rows) -> list[Any]:
        """fn(i) for every row in `rows`, in the pool's threads; results in order.

        Each row is touched by one call at a time and the calls share no state but
        per-row entries, so the outcome does not depend on the threads' order.
        """
        rows = list(rows)
        if self.pool is None or len(rows) < 2:
            return [fn(i) for i in rows]
        return list(self.pool.map(fn, rows))

    def per_seed(self, x: np.ndarray) -> np.ndarray:
        """Sums a per-row array over each seed's streams: [S * k] -> [S]."""
        return np.asarray(x).reshape(-1, self.streams).sum(axis=1)

    def reset_rows(self, rows) -> None:
        """Starts the next episode of each row in `rows`, in parallel."""
        self._map(self.reset, rows)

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
                    self.watchdog.arm(i, self.envs[i])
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
                    self.watchdog.disarm(i)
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
        self.reset_rows(range(len(self)))

    def step(self, actions: np.ndarray, active: np.ndarray | None = None):
        """Steps every active environment once, in parallel.

        Args:
          actions: i32[R]; active: bool[R] or None (all).

        Returns:
          (next_obs u8[R,...], reward f32[R], terminated bool[R], truncated bool[R],
          episode_return f64[R] — the finished episode's return where it ended, else 0).
          Inactive environments report zeros and do not move.
        """
        R = len(self)
        active = np.ones(R, bool) if active is None else active
        next_obs = self.obs.copy()
        reward = np.zeros(R, np.float32)
        term, trunc = np.zeros(R, bool), np.zeros(R, bool)
        finished = np.zeros(R, np.float64)

        def step_row(i: int) -> None:
            a = int(actions[i])
            next_obs[i], r, term[i], trunc[i], _ = self._guarded(
                i, lambda: self.envs[i].step(a))
            reward[i] = r
            self.actions[i].append(a)
            self.returns[i] += r
            finished[i] = self.returns[i]

        self._map(step_row, np.flatnonzero(active))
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
        rows = list(zip(state["rng"], state["episode_seed"], state["actions"], strict=True))
        if len(rows) != len(self):
            raise ValueError(f"the checkpoint holds {len(rows)} environments, this group "
                             f"{len(self)}")

        def restore_row(i: int) -> None:
            rng_state, seed, actions = rows[i]
            self.rngs[i].bit_generator.state = rng_state
            self.replay_episode(i, int(seed), actions)

        self._map(restore_row, range(len(self)))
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
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)


@dataclasses.dataclass
class Carry:
    """What acting carries from one environment step to the next, per row (a seed's
    environment): a transition waiting for its guidance reward (``pending``, with its
    ``action`` and ``reward``), and the step's state and sub-goal in the guidance reward's
    space (``phi``, ``g``: [S, k, ...] on the learner's devices; None before the first
    step, and for agents without guidance). The actor saves and restores it with each
    checkpoint (``Actor.state_dict``)."""

    pending: np.ndarray  # bool[R]
    action: np.ndarray  # i32[R]
    reward: np.ndarray  # f32[R]
    phi: Any = None
    g: Any = None

    @classmethod
    def empty(cls, rows: int) -> Carry:
        return cls(np.zeros(rows, bool), np.zeros(rows, np.int32), np.zeros(rows, np.float32))


class Actor:
    """Acting for this process's seeds: one step of each seed's k training environments,
    stored in the replay, and the state that acting carries from one step to the next.

    Each transition is written to the replay once, complete. A memory agent's guidance
    reward r^i of a transition needs the state the transition arrives in, in the guidance
    reward's space, which the next step's act call computes: the actor holds such a
    transition (its action and reward) with the previous step's φ and g in its ``Carry``
    (``self.carry``) and writes it once that call has returned. A final state is never
    acted on, so it is encoded at once (`learner.guide_state`) and the episode's last
    transition is written in its own step.
    Agents without guidance write every transition in the step that makes it.

    Args:
      envs: the training environments (`EnvGroup`, k = `envs.streams` per seed).
      replay: this process's `sgrl.replay.Replay`.
      learner: the run's jitted functions (`sgrl.compiled.Learner`: `act`, `guidance`,
        `guide_state`, `uses_memory`).
      mesh: the run's `sgrl.parallel.SeedMesh`.
      timers: the run's `sgrl.epoch.Timers`; the step times its blocks as
        "act_time" and "env_time".
    """

    def __init__(self, envs: EnvGroup, replay, learner, mesh, timers: Timers):
        self.envs, self.replay, self.learner, self.mesh = envs, replay, learner, mesh
        self.timers = timers
        self.k = envs.streams
        R = len(envs)
        self.seed_of_row = np.repeat(np.arange(R // self.k), self.k)
        self.carry = Carry.empty(R)

    def streams(self, rows: np.ndarray) -> np.ndarray:
        """[S * k, ...] host rows -> [S, k, ...], the learner's layout."""
        return rows.reshape(-1, self.k, *rows.shape[1:])

    def start(self) -> None:
        """Resets every environment and stores each episode's first frame (a new run)."""
        self.envs.reset_all()
        self.replay.start(self.envs.obs)

    def step(self, params, memory, keys, counter: int, epsilon: float,
             stats: EpochStats) -> None:
        """One ε-greedy step of every environment, stored in the replay.

        Args:
          params, memory, keys: the learner's [S] parameters, memory and acting keys.
          counter: the environment step (environment j of a seed acts with the key of
            step `counter + j`).
          stats: the epoch's `sgrl.epoch.EpochStats`, which the step adds to.
        """
        envs, mesh, learner, carry = self.envs, self.mesh, self.learner, self.carry
        with self.timers.timed("act_time"):
            actions, aux = learner.act(params, memory, mesh.shard(self.streams(envs.obs)),
                                       keys, counter, epsilon)
            # (Conditions on seeds are agreed across processes: every process must launch
            # the same jitted programs in the same order. With one process `any` is free.)
            held = learner.uses_memory and mesh.any(carry.pending.any())
            if held:
                r_i = self._guidance(params, carry.phi, aux["guide_x"], carry.g)
            actions = mesh.local(actions).reshape(-1)
        if held:  # (host work: outside act_time)
            self._write(carry.action, carry.reward, r_i, carry.pending, envs.obs, stats)
        with self.timers.timed("env_time"):
            next_obs, reward, term, trunc, finished = envs.step(actions)
        np.add.at(stats.action_counts, (self.seed_of_row, actions), 1)
        ended = term | trunc
        if learner.uses_memory:
            self.carry = Carry(pending=~ended, action=actions.astype(np.int32),
                               reward=reward.astype(np.float32), phi=aux["guide_x"],
                               g=aux["guide_g"])
            r_i = np.zeros_like(reward)
            if mesh.any(ended.any()):  # the final state is never acted on: encode it
                x_final = learner.guide_state(params, memory,
                                              mesh.shard(self.streams(next_obs)))
                r_i = self._guidance(params, aux["guide_x"], x_final, aux["guide_g"])
            self._write(actions, reward, r_i, ended, next_obs, stats, term, trunc)
        else:
            self.replay.add(actions, reward, np.zeros_like(reward), term, trunc, next_obs)
        for i in np.flatnonzero(ended):
            stats.train_returns[self.seed_of_row[i]].append(float(finished[i]))
        with self.timers.timed("env_time"):
            envs.reset_rows(np.flatnonzero(ended))
        if ended.any():
            self.replay.start(envs.obs, ended)

    def _guidance(self, params, phi_tm1, phi_t, g_tm1) -> np.ndarray:
        """r^i f32[R] of every row's step from the guidance-space states and sub-goal."""
        return self.mesh.local(self.learner.guidance(params, phi_tm1, phi_t, g_tm1)).reshape(-1)

    def _write(self, action, reward, r_i, which: np.ndarray, next_obs, stats,
               term=None, trunc=None) -> None:
        """Writes the complete transitions of the rows in `which` (a held transition did
        not end its episode: term and trunc default to False)."""
        if not which.any():
            return
        no = np.zeros_like(which)
        self.replay.add(action, reward, r_i, no if term is None else term,
                        no if trunc is None else trunc, next_obs, which)
        stats.guidance_sum += self.envs.per_seed(np.where(which, r_i, 0.0))
        stats.guidance_count += int(which.sum())

    # --------------------------------------------------------------- resume
    def state_dict(self) -> dict[str, Any]:
        """JSON-able; the keys of a checkpoint's host record."""
        local = lambda x: None if x is None else self.mesh.local(x).tolist()  # noqa: E731
        c = self.carry
        return {"train_envs": self.envs.host_state(), "pending": c.pending.tolist(),
                "pending_action": c.action.tolist(), "pending_reward": c.reward.tolist(),
                "prev_phi": local(c.phi), "prev_g": local(c.g)}

    def load_state_dict(self, host: dict[str, Any]) -> None:
        """Puts the environments and the carried state back (`EnvGroup.restore`).

        Raises:
          ValueError: a checkpoint of the earlier format in which a memory agent's
            transitions waited for their guidance reward inside the replay: it cannot
            resume exactly under this version.
        """
        pending = np.asarray(host["pending"], bool)
        if pending.any() and "pending_action" not in host:
            raise ValueError(
                "this checkpoint was written by an sgrl that stored a transition before its "
                "guidance reward was known (before each transition was written once); it "
                "cannot resume exactly here: train into a new --run-dir, or resume it with "
                "the sgrl that wrote it (its commit is in the run's log)")
        self.envs.restore(host["train_envs"])
        carry = Carry.empty(len(pending))
        carry.pending = pending
        if "pending_action" in host:
            carry.action[:] = host["pending_action"]
            carry.reward[:] = host["pending_reward"]
        if host["prev_phi"] is not None:
            # [S, k, ...] (checkpoints from before envs_per_seed hold [S, ...]: k = 1).
            S = len(self.envs) // self.k
            as_f32 = lambda x: np.reshape(np.asarray(x, np.float32), (S, self.k, -1))  # noqa: E731
            carry.phi, carry.g = self.mesh.shard((as_f32(host["prev_phi"]),
                                                  as_f32(host["prev_g"])))
        self.carry = carry
