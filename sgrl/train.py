"""The epoch loop: act → store → update → evaluate → log → checkpoint, for S seeds at once.

Every seed is an independent run with seed `cfg.seed + i`; the learner state,
the replay and the memory cache carry a leading `[S]` axis and one
`jit(vmap(update))` trains them all. The host loops over environments only.

A run is a function of its config: episode seeds come from per-seed
`SeedSequence`s, acting keys are `fold_in(key(seed), step)`, replay sampling has
its own per-seed generator, and everything that is not derivable (learner state,
replay, RNG states, the episode in progress as seed + actions) is checkpointed,
so a killed run resumes to the same metrics, line for line.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sgrl import allocator, envs, parallel, seeding, subgoals
from sgrl import learner as L
from sgrl.actors import Actor, EnvGroup
from sgrl.checkpoint import Checkpointer
from sgrl.compiled import Learner, select_seeds
from sgrl.config import Config, resolve
from sgrl.epoch import EpochStats, Timers
from sgrl.evaluation import play_episodes
from sgrl.logs import MetricsLog, TensorBoard, plot_curves
from sgrl.runs import (
    RunError,
    kernels_backend,
    learner_config,
    load_memory,
    make_replay,
)

# Fields that may change when the same run directory is started again: extending a
# finished run by more epochs, or turning the plot off, does not change what was done.
# The device count changes float rounding only (docs/scale.md).
RESUMABLE_FIELDS = ("epochs", "plot", "keep_checkpoints", "devices")


class Stopped(Exception):
    """SIGINT or SIGTERM stopped the run after it saved a checkpoint; `signum` says which."""

    def __init__(self, signum: int, step: int):
        super().__init__(f"stopped by signal {signum} at step {step}; checkpoint saved. "
                         "Run the same command to resume.")
        self.signum = signum


# --------------------------------------------------------------------------- set-up
def prepare_run_dir(cfg: Config) -> bool:
    """Creates the run directory or checks that it belongs to this config.

    Returns:
      True when the directory holds this run already (resume), False for a new run.
    """
    run = Path(cfg.run_dir)
    saved = run / "config.json"
    if saved.exists():
        # A field added to Config after the run started is absent from its config.json;
        # its default is what that run did (each new field's default keeps the old
        # behaviour), so it is read as the default rather than refused as a change.
        defaults = {f.name: f.default for f in dataclasses.fields(Config)}
        old = {**defaults, **json.loads(saved.read_text())}
        new = dataclasses.asdict(cfg)
        diff = sorted(k for k in set(old) | set(new)
                      if old.get(k) != new.get(k) and k not in RESUMABLE_FIELDS)
        if diff:
            changes = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in diff)
            raise RunError(f"{run} holds another run ({changes}). Pass another --run-dir "
                           "(RUN=...), or delete that directory to start over.")
        _write_atomic(saved, cfg.to_json())
        return True
    if run.exists() and any(run.iterdir()):
        raise RunError(f"{run} exists and is not an sgrl run (no config.json); "
                       "pass another --run-dir (RUN=...)")
    run.mkdir(parents=True, exist_ok=True)
    _write_atomic(saved, cfg.to_json())
    return False


def _prepare_run_dir_once(cfg: Config, mesh: parallel.SeedMesh) -> bool:
    """`prepare_run_dir` in the first process; every process gets its answer or error."""
    outcome: list = [None, None]
    if mesh.primary:
        try:
            outcome[0] = prepare_run_dir(cfg)
        except RunError as e:
            outcome[1] = str(e)
    resume, error = mesh.gather_json(outcome)[0]
    if error is not None:
        raise RunError(error)
    return bool(resume)


def _host_of_process(host: dict, mesh: parallel.SeedMesh) -> dict:
    """This process's record in a checkpoint's host state (older ones hold one, unwrapped)."""
    records = host.get("processes", [host])
    if len(records) != mesh.processes:
        raise RunError(f"the checkpoint was written by {len(records)} process(es); resume it "
                       f"with as many (this run has {mesh.processes})")
    return records[mesh.process]


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def epsilon(cfg: Config, epoch: int) -> float:
    """ε of an epoch: eps_start × eps_decay^epoch, floored at eps_min."""
    return max(cfg.eps_min, cfg.eps_start * cfg.eps_decay**epoch)


class BestModels:
    """Each seed's best parameters so far, by mean evaluation return: the paper's tables
    report the best model, so it is kept beside the latest one in every checkpoint.

    `params` ([S]-stacked, on the learner's devices) goes into the checkpoint's arrays,
    `state_dict()` into its host record.
    """

    def __init__(self, params, num_seeds: int):
        self.params = jax.tree.map(jnp.copy, params)
        self.returns = np.full(num_seeds, -np.inf)
        self.epochs = np.full(num_seeds, -1)

    def track(self, epoch: int, eval_returns: list[list[float]], params,
              mesh: parallel.SeedMesh) -> None:
        """Keeps `params` for every seed whose mean evaluation return beat its best."""
        means = np.array([np.mean(r) for r in eval_returns])
        better = means > self.returns
        if mesh.any(better.any()):
            self.params = select_seeds(mesh.shard(better), params, self.params)
            self.returns = np.where(better, means, self.returns)
            self.epochs = np.where(better, epoch, self.epochs)

    def state_dict(self) -> dict[str, Any]:
        return {"best_return": self.returns.tolist(), "best_epoch": self.epochs.tolist()}

    def load_state_dict(self, params, host: dict[str, Any]) -> None:
        self.params = params
        self.returns = np.asarray(host["best_return"], float)
        self.epochs = np.asarray(host["best_epoch"], int)


class ExpertBatches:
    """LfD's batches: the expert's (state, action) pairs, drawn by per-seed generators.

    LfD trains on them only; the rest of a batch (rewards, the n-step fields) is 0.
    """

    def __init__(self, memory: subgoals.Memory, actions: np.ndarray, seeds: list[int]):
        self.frames, self.pairs = np.asarray(memory.frames), np.asarray(memory.pairs)
        self.actions = actions
        self.rngs = [seeding.rng(s, seeding.EXPERT_BATCH) for s in seeds]

    def sample(self, batch_size: int, n_step: int) -> L.Batch:
        idx = np.stack([r.integers(len(self.pairs), size=batch_size) for r in self.rngs])
        obs = self.frames[self.pairs[idx, 0]]
        zeros = np.zeros(idx.shape + (n_step,), np.float32)
        return L.Batch(obs=obs, action=self.actions[idx].astype(np.int32), obs_tp1=obs,
                       rewards=zeros, guidance=zeros, terminated=zeros, truncated=zeros,
                       obs_tpn=obs)

    def state_dict(self) -> dict[str, Any]:
        return {"expert_rng": [r.bit_generator.state for r in self.rngs]}

    def load_state_dict(self, host: dict[str, Any]) -> None:
        for r, state in zip(self.rngs, host["expert_rng"], strict=True):
            r.bit_generator.state = state


# ------------------------------------------------------------------------- the run
class Run:
    """One training run of S seeds: its environments, buffers, learner and counters.

    `train` drives it one environment step at a time: ``collect`` (act, store in the
    replay), ``learn`` (the updates that step called for), and at an epoch's end
    ``finish_epoch`` (evaluate, track the best models, log), then ``save``.
    """

    def __init__(self, cfg: Config, env_fn=None):
        self.cfg = cfg
        # Everything that can refuse the run comes before the run directory is touched.
        self.mesh = mesh = parallel.SeedMesh(cfg.seeds, cfg.devices)
        self.all_seeds = [cfg.seed + i for i in range(cfg.seeds)]
        memory, expert_actions = load_memory(cfg, self.all_seeds)
        kernels_backend(cfg)  # --kernels native where they are not built: refused here
        self.resume = _prepare_run_dir_once(cfg, mesh)
        self.run_dir = Path(cfg.run_dir)
        # This process's seeds: the host side (environments, replay, bookkeeping) holds
        # only these; the learner's arrays are global, sharded over the mesh.
        self.seeds = [self.all_seeds[i] for i in mesh.local_seeds]
        self.memory = mesh.put(memory, subgoals.seed_axes(memory))
        self.expert = (None if expert_actions is None
                       else ExpertBatches(memory, expert_actions, self.seeds))
        env_fn = env_fn or envs.factory(cfg.task, cfg.profile, cfg.timeout)
        self.k = k = cfg.envs_per_seed
        train_envs = EnvGroup(env_fn, self.seeds, seeding.TRAIN_ENVS, cfg.engine_timeout, k)
        # Evaluation plays on one environment per seed whatever k is: its episodes and
        # keys, and so the curves, do not depend on how training gathered experience.
        self.eval_envs = EnvGroup(env_fn, self.seeds, seeding.EVAL_ENVS, cfg.engine_timeout)
        # The same evaluation episodes at every epoch: curves measure the agent, not the draw.
        self.eval_seeds = [[int(r.integers(2**31 - 1)) for _ in range(cfg.eval_episodes)]
                           for r in self.eval_envs.rngs]
        self.obs_shape = train_envs.obs.shape[1:]
        self.lcfg = learner_config(cfg, int(train_envs.envs[0].action_space.n))
        self.learner = Learner(self.lcfg, self.memory, mesh)
        self.replay = make_replay(cfg, self.seeds, self.obs_shape)
        # One root key per seed, split by purpose: learner init, acting, evaluation.
        k_init, act_keys, eval_keys = jnp.stack(
            [jax.random.split(jax.random.key(s), 3) for s in self.all_seeds], axis=1)
        state = jax.vmap(lambda k: L.init(k, self.lcfg, self.obs_shape))(k_init)
        self.state, self.act_keys, self.eval_keys = mesh.put((state, act_keys, eval_keys))
        self.timers = Timers()
        self.actor = Actor(train_envs, self.replay, self.learner, mesh, self.timers)
        self.checkpointer = Checkpointer(self.run_dir, cfg.keep_checkpoints)
        self.t = 0  # environment steps per seed (of all its k environments)
        self.updates = 0
        self._new_epoch_accumulators()
        self.stop_signal: int | None = None
        self.best = BestModels(self.state.params, len(self.seeds))

    def _new_epoch_accumulators(self) -> None:
        self.stats = EpochStats(len(self.seeds), self.lcfg.num_actions)
        self.timers.reset()

    def collect(self) -> None:
        """One step of each seed's k environments, stored in the replay (`Actor.step`);
        the step counter `t` moves on by k."""
        eps = epsilon(self.cfg, self.t // self.cfg.steps_per_epoch)
        self.actor.step(self.state.params, self.memory, self.act_keys, self.t, eps, self.stats)
        self.t += self.k

    # --------------------------------------------------------------- learning
    def learn(self) -> None:
        """The updates the last `collect` called for — one per `update_every` environment
        steps it crossed (k steps, one per environment) — once each seed's buffer holds a
        batch. (The buffer does not change between them: it is checked once.)"""
        ue, cfg = self.cfg.update_every, self.cfg
        due = self.t // ue - (self.t - self.k) // ue
        if not due or self.mesh.any(self.replay.size().min() < cfg.batch_size):
            return
        for _ in range(due):
            self.learn_step()

    def learn_step(self) -> None:
        """One update of every seed."""
        cfg = self.cfg
        refresh_due = cfg.memory_refresh and self.updates % cfg.memory_refresh == 0
        if refresh_due and self.learner.uses_memory:
            self.refresh_memory()
        batch = (self.replay.sample(cfg.batch_size) if self.expert is None
                 else self.expert.sample(cfg.batch_size, cfg.n_step))
        with self.timers.timed("update_time"):
            self.state, metrics, finite = self.learner.update(self.state,
                                                              self.mesh.shard(batch),
                                                              self.memory)
            # The host waits for the update here, and reads its metrics: the next act
            # needs the updated parameters anyway, so reading them once per log would
            # move this wait, not remove it. (All host work beside the timed blocks,
            # `host_time`, was 1.4% of a basic dqn unit's epoch time and 1.3% of an ours
            # unit's: results/study/basic/{dqn,ours}/seed0/metrics.jsonl.)
            finite = self.mesh.gather(finite)
        self.updates += 1
        if not finite.all():
            self._non_finite(~finite)
        metrics = self.mesh.local(metrics)
        metrics["nan_skipped"] = self.mesh.local(~finite).astype(np.float32)
        self.stats.update_metrics.append(metrics)

    def refresh_memory(self) -> None:
        probe = None
        if self.stats.refresh_changed is None and not self.mesh.any(self.replay.size().min() < 1):
            # The epoch's first refresh: which chosen pairs of a batch of states it changes.
            probe = self.mesh.shard(self.diagnostic_batch(tag=1).obs)
            before = self.mesh.local(self.learner.chosen(self.state.params, probe, self.memory))
        with self.timers.timed("refresh_time"):
            self.memory = self.learner.refresh(self.state.params, self.memory)
            jax.block_until_ready(self.memory.cache)
        if probe is not None:
            after = self.mesh.local(self.learner.chosen(self.state.params, probe, self.memory))
            kept = (np.asarray(before)[..., :, None] == np.asarray(after)[..., None, :]).any(-1)
            self.stats.refresh_changed = (1.0 - kept.mean(axis=(1, 2))).tolist()

    def diagnostic_batch(self, tag: int = 0) -> L.Batch:
        """A replay batch drawn with its own generators (a function of the seed, the step
        and `tag`), so diagnostics never change the training batches."""
        rngs = [seeding.rng(s, seeding.DIAGNOSTICS, self.t, tag) for s in self.seeds]
        return self.replay.sample(self.cfg.batch_size, rngs)

    def diagnostics(self) -> dict[str, np.ndarray]:
        """`sgrl.learner.DIAGNOSTICS` on one diagnostic batch, per seed ({} before data)."""
        if self.mesh.any(self.replay.size().min() < 1):
            return {}
        out = self.learner.diagnose(self.state, self.mesh.shard(self.diagnostic_batch()),
                                    self.memory)
        return {k: np.asarray(v) for k, v in self.mesh.local(out).items()}

    def _non_finite(self, bad: np.ndarray) -> None:
        seeds = [self.all_seeds[i] for i in np.flatnonzero(bad)]
        where = f"update {self.updates} (environment step {self.t}) of seed(s) {seeds}"
        if self.cfg.nan_policy == "skip":
            print(f"warning: non-finite loss or parameters at {where}; update skipped",
                  file=sys.stderr)
            return
        steps = self.checkpointer.steps()
        last = f"step {steps[-1]}" if steps else "none yet"
        raise RunError(f"non-finite loss or parameters at {where}. The update was not "
                       f"applied; the last good checkpoint is {last} under "
                       f"{self.checkpointer.directory}. Lower --lr, or pass --nan-policy skip "
                       "to skip such updates.")

    # ------------------------------------------------------------- evaluation
    def evaluate(self, epoch: int) -> list[list[float]]:
        """The same `eval_episodes` episodes per seed, played ε-greedily (eval_epsilon)."""
        act = self.learner.policy(self.state.params, self.memory, self.eval_keys,
                                  epoch * 1_000_000, self.cfg.eval_epsilon)
        return play_episodes(self.eval_envs, self.eval_seeds, act, self.mesh.any)

    # --------------------------------------------------------------- logging
    def finish_epoch(self, epoch: int, epoch_start: float, start: float,
                     log: MetricsLog) -> list[dict[str, Any]]:
        """Evaluates, tracks the best models, writes the epoch's lines (every seed's) to
        `log` and starts the next epoch's accumulators; returns the lines."""
        with self.timers.timed("eval_time"):
            eval_returns = self.evaluate(epoch)
        self.best.track(epoch, eval_returns, self.state.params, self.mesh)
        now = time.perf_counter()
        lines = self.epoch_lines(epoch, eval_returns, now - epoch_start, now - start)
        lines = [line for part in self.mesh.gather_json(lines) for line in part]  # all seeds
        self._new_epoch_accumulators()
        log.write(lines)
        return lines

    def epoch_lines(self, epoch: int, eval_returns, epoch_time: float,
                    wall_time: float) -> list[dict[str, Any]]:
        """The metrics lines of a finished epoch, one per seed."""
        cfg = self.cfg
        means: dict[str, np.ndarray] = {}
        stats = self.stats
        if stats.update_metrics:
            stacked = stats.update_metrics
            for name in stacked[0]:
                means[name] = np.mean(np.stack([np.asarray(m[name]) for m in stacked]), 0)
        guidance = stats.guidance_sum / max(1, stats.guidance_count / len(self.seeds))
        diagnostics = self.diagnostics()
        actions = stats.action_counts / np.maximum(1, stats.action_counts.sum(1, keepdims=True))
        env_steps = cfg.steps_per_epoch
        train_envs = self.actor.envs
        train_restarts = train_envs.per_seed(train_envs.restarts)
        lines = []
        for i, seed in enumerate(self.seeds):
            line = dict(task=cfg.task, agent=cfg.agent, seed=seed, epoch=epoch,
                        env_steps=self.t, updates=self.updates, epsilon=epsilon(cfg, epoch),
                        eval_return_mean=float(np.mean(eval_returns[i])),
                        eval_return_std=float(np.std(eval_returns[i])),
                        eval_episodes=len(eval_returns[i]),
                        train_episode_returns=stats.train_returns[i],
                        train_episodes=len(stats.train_returns[i]),
                        guidance_mean=float(guidance[i]),
                        env_restarts=int(train_restarts[i] + self.eval_envs.restarts[i]))
            line.update({k: float(np.asarray(v)[i].mean()) for k, v in means.items()})
            line.update({k: float(v[i]) for k, v in diagnostics.items()})
            line.update(train_action_frac=[round(float(x), 4) for x in actions[i]],
                        refresh_pairs_changed=(None if stats.refresh_changed is None
                                               else float(stats.refresh_changed[i])))
            line.update(epoch_time=epoch_time, wall_time=wall_time,
                        env_steps_per_s=env_steps * cfg.seeds / epoch_time,
                        updates_per_s=len(stats.update_metrics) * cfg.seeds / epoch_time,
                        host_time=epoch_time - sum(self.timers.seconds.values()),
                        **self.timers.seconds)
            lines.append(line)
        return lines

    # ---------------------------------------------------------- checkpoints
    def save(self) -> None:
        """Checkpoints everything that is not derivable from the config, at step `t`: the
        arrays of the learner, the memory cache, the best models and the replay, and a
        host record that is the sum of its parts' `state_dict`s."""
        host = {"t": self.t, "updates": self.updates, **self.actor.state_dict(),
                "eval_restarts": self.eval_envs.restarts.tolist(),
                "replay_rng": self.replay.rng_states(), **self.stats.state_dict(),
                **self.best.state_dict(),
                **(self.expert.state_dict() if self.expert is not None else {})}
        # One host record per process (its seeds); the replay goes in as global arrays, so
        # orbax writes each process's seeds from that process (its multi-host path).
        host = {"processes": self.mesh.gather_json(host)}
        self.checkpointer.save(self.t, self._arrays(), self.mesh.shard(self.replay.state_dict()),
                               host)

    def _arrays(self) -> dict[str, Any]:
        return {"train": self.state, "cache": self.memory.cache, "mask": self.memory.mask,
                "best_params": self.best.params}

    def restore(self) -> list[str]:
        """Loads the newest readable checkpoint; returns warnings about skipped ones."""
        out = self.checkpointer.restore(self._arrays(), self.mesh.shard(self.replay.state_dict()))
        if out is None:
            return []
        _, arrays, replay, host, warnings = out
        host = _host_of_process(host, self.mesh)
        self.state = arrays["train"]
        self.memory = self.memory.replace(cache=arrays["cache"], mask=arrays["mask"])
        self.best.load_state_dict(arrays["best_params"], host)
        self.replay.load_state_dict(self.mesh.local(replay), host["replay_rng"])
        self.t, self.updates = host["t"], host["updates"]
        try:
            self.actor.load_state_dict(host)
        except ValueError as e:  # a checkpoint this version cannot resume exactly
            raise RunError(f"{self.run_dir}: {e}") from None
        self.eval_envs.restarts[:] = host["eval_restarts"]
        self.stats.load_state_dict(host)
        if self.expert is not None:
            self.expert.load_state_dict(host)
        return warnings

    def stop_requested(self) -> bool:
        """A stop signal reached this process or (multi-host) any other one."""
        if self.mesh.any(self.stop_signal is not None) and self.stop_signal is None:
            self.stop_signal = signal.SIGTERM  # (another process was stopped)
        return self.stop_signal is not None

    def close(self) -> None:
        self.checkpointer.close()
        self.actor.envs.close()
        self.eval_envs.close()


# ------------------------------------------------------------------------ the loop
def train(cfg: Config, env_fn=None, progress_fn=None) -> tuple[Any, list[dict[str, Any]]]:
    """Trains `cfg.seeds` seeds of `cfg.agent` on `cfg.task`, resuming `cfg.run_dir` if it exists.

    Args:
      cfg: the run's config (task defaults are filled by `resolve`). The run is a
        function of it: every seed is `cfg.seed + i`, so there is no key argument.
      env_fn: `env_fn() -> gymnasium.Env`, called once per environment (and again
        when an engine is restarted); an env's `reset(seed=...)` must make the episode
        a function of the seed and the actions, with u8[h, w, 1] observations and
        `cfg.task`'s Discrete actions. None: `sgrl.envs.factory(cfg.task, cfg.profile,
        cfg.timeout)`, ViZDoom. A custom `env_fn` is not recorded in `config.json`:
        resuming such a run needs the same `env_fn` again.
      progress_fn: `progress_fn(epoch, lines)`, called after each epoch with that epoch's
        metrics lines (one per seed; every line so far is in `metrics.jsonl`). None:
        `EpochReport`, which writes TensorBoard events and `curves.png` and prints a
        line per epoch (on the first process of a multi-process run). A callable of
        your own replaces it; `EpochReport(cfg, run_dir)` can be called from it.

    Returns:
      (params with a leading [S] axis, every metrics line of the run).
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    parallel.initialize()  # (before any JAX computation, when the environment asks for it)
    cfg = resolve(cfg, backend=parallel.backend())
    run, report = Run(cfg, env_fn), None
    primary = run.mesh.primary
    try:
        warnings = run.restore() if run.resume else []
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        if run.t == 0 and not run.replay.started.any():
            run.actor.start()
        spe, total = cfg.steps_per_epoch, cfg.epochs * cfg.steps_per_epoch
        log = MetricsLog(run.run_dir, resume_epoch=run.t // spe, write=primary)
        if progress_fn is None and primary:
            progress_fn = report = EpochReport(cfg, run.run_dir, log.lines)
        print(f"sgrl: {cfg.agent} on {cfg.task} ({cfg.profile}), {cfg.seeds} seed(s) on "
              f"{run.mesh.describe()}, preset {cfg.preset} -> {run.run_dir}"
              + (f" (resuming at step {run.t})" if run.t else ""))
        print(f"sgrl: replay {run.replay.bytes_per_seed() / 2**20:.1f} MiB per seed, expert "
              f"memory {int(run.mesh.local(run.memory.mask)[0].sum())} pairs, allocator "
              f"{allocator.active()}, kernels "
              f"{run.lcfg.backend.name}")
        if (advice := allocator.advice()) is not None:
            print(advice, flush=True)
        handlers = _catch_stop_signals(run)
        start = time.perf_counter()
        epoch_start = start
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/"
                      "{task.total} steps"), TimeRemainingColumn(), transient=False) as bar:
            task = bar.add_task(f"epoch {run.t // spe}", total=total, completed=run.t)
            while run.t < total and not run.stop_requested():
                epoch = run.t // spe
                if run.t % spe == 0:
                    epoch_start = time.perf_counter()
                    if run.learner.uses_memory and cfg.memory_refresh == 0:
                        run.refresh_memory()
                run.collect()
                run.learn()
                bar.update(task, completed=run.t)
                if run.t % spe:
                    continue
                lines = run.finish_epoch(epoch, epoch_start, start, log)
                if progress_fn is not None:
                    progress_fn(epoch, lines)
                bar.update(task, description=f"epoch {epoch + 1} eval "
                           f"{np.mean([m['eval_return_mean'] for m in lines]):.2f}")
                if (epoch + 1) % cfg.checkpoint_every == 0 or run.t == total:
                    run.save()
        _restore_signals(handlers)
        print(f"sgrl: {_memory_report(len(run.seeds))}")
        if run.stop_signal is not None:
            if run.t not in run.checkpointer.steps():  # (a stop right after an epoch's save)
                run.save()
            raise Stopped(run.stop_signal, run.t)
        return run.state.params, log.lines
    finally:
        if report is not None:
            report.close()
        run.close()


class EpochReport:
    """`train`'s default `progress_fn`: TensorBoard events (`tb/`), `curves.png` (when
    `cfg.plot`) and one printed line per epoch.

    Args:
      cfg: the run's resolved config; run_dir: where it writes.
      history: every metrics line so far, kept up to date by the caller (the plot reads
        it); None reads `run_dir/metrics.jsonl` at each epoch instead.
    """

    def __init__(self, cfg: Config, run_dir: str | os.PathLike,
                 history: list[dict[str, Any]] | None = None):
        self.cfg, self.run_dir, self.history = cfg, Path(run_dir), history
        self.board = TensorBoard(self.run_dir, cfg.seeds, cfg.seed)

    def __call__(self, epoch: int, lines: list[dict[str, Any]]) -> None:
        cfg = self.cfg
        self.board.write(lines)
        if cfg.plot:
            history = self.history
            if history is None:
                history = [json.loads(x) for x in
                           (self.run_dir / "metrics.jsonl").read_text().splitlines()]
            plot_curves(history, self.run_dir / "curves.png", f"{cfg.task} ({cfg.profile})")
        mean = np.mean([m["eval_return_mean"] for m in lines])
        print(f"epoch {epoch + 1}/{cfg.epochs}: eval return {mean:.2f} (mean of "
              f"{cfg.seeds} seed(s)), eps {lines[0]['epsilon']:.3f}, "
              f"{lines[0]['env_steps_per_s']:.0f} env steps/s", flush=True)

    def close(self) -> None:
        self.board.close()


def _memory_report(num_seeds: int) -> str:
    """Peak resident memory of the trainer, and the engines' current memory."""
    import resource

    import psutil

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    engines = sum(c.memory_info().rss for c in psutil.Process().children(recursive=True)
                  if "vizdoom" in c.name()) / 2**20
    return (f"peak memory {peak:.0f} MiB in the trainer ({peak / num_seeds:.0f} MiB per seed, "
            f"shared parts included), {engines:.0f} MiB in the engines")


def _catch_stop_signals(run: Run) -> dict:
    """SIGINT and SIGTERM stop the loop at the next step boundary, which then checkpoints."""
    def handler(signum, frame):
        del frame
        run.stop_signal = signum

    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


def _restore_signals(handlers: dict) -> None:
    for s, h in handlers.items():
        signal.signal(s, h)
