"""Environment throughput: agent steps per second per task, and what the 80×80 downscale costs.

Run: ``.venv/bin/python -m experiments.bench env`` (or ``make bench``).

For each task (paper profile, frame-skip 4, uniformly random actions):

- *engine*: ``DoomGame.make_action(a, 4)`` + ``get_state()``, the engine step alone;
- *env*: ``DoomEnv.step`` — engine + downscale + bookkeeping, what an actor sees;
- *privileged*: ``DoomEnv.step`` + ``privileged_state()`` with labels/objects on,
  what a scripted expert sees;
- *downscale*: ``sgrl.envs.downscale`` on the task's own frames, as a share of the
  engine step (the budget is 20%).

Each number is the median of ``repeats`` interleaved runs, so that load from other
processes on a shared machine hits all columns alike.
"""

from __future__ import annotations

import time

import numpy as np

from sgrl import envs, tasks


def _engine_seconds(env: envs.DoomEnv, actions: np.ndarray) -> float:
    """Seconds per step of the bare engine (no downscale, no Python env layer)."""
    n = env.action_space.n
    game, table = env.game, np.eye(n, n - 1, k=-1).tolist()  # row 0: no-op
    game.new_episode()
    start = time.perf_counter()
    for a in actions:
        if game.is_episode_finished():
            game.new_episode()
        game.make_action(table[a], env.frame_skip)
        game.get_state()
    return (time.perf_counter() - start) / len(actions)


def _env_seconds(env: envs.DoomEnv, actions: np.ndarray, privileged: bool = False) -> float:
    """Seconds per ``DoomEnv.step`` (plus ``privileged_state()`` when asked)."""
    env.reset()
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(int(a))
        if privileged:
            env.privileged_state()
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - start) / len(actions)


def _downscale_seconds(frames: list[np.ndarray], fn=envs.downscale, reps: int = 5) -> float:
    """Seconds per frame of ``fn`` over real frames u8[240, 320]."""
    start = time.perf_counter()
    for _ in range(reps):
        for frame in frames:
            fn(frame)
    return (time.perf_counter() - start) / (reps * len(frames))


def _sample_frames(env: envs.DoomEnv, actions: np.ndarray, n: int = 100) -> list[np.ndarray]:
    """Engine frames u8[240, 320] from a short random rollout."""
    env.reset()
    frames = []
    for a in actions[:n]:
        frames.append(env.game.get_state().screen_buffer.copy())
        if any(env.step(int(a))[2:4]):
            env.reset()
    return frames


def bench_task(name: str, steps: int = 300, repeats: int = 5, seed: int = 0) -> dict[str, float]:
    """Measures one task; returns seconds per step for each column of the table."""
    rng = np.random.default_rng(seed)
    env, priv = envs.make(name), envs.make(name, privileged=True)
    try:
        env.reset(seed=seed)
        priv.reset(seed=seed)
        actions = rng.integers(0, env.action_space.n, size=steps)
        frames = _sample_frames(env, actions)
        runs = [
            (_engine_seconds(env, actions), _env_seconds(env, actions),
             _env_seconds(priv, actions, privileged=True), _downscale_seconds(frames))
            for _ in range(repeats)
        ]
    finally:
        env.close()
        priv.close()
    engine, full, privileged, down = np.median(np.array(runs), axis=0)
    return {"engine": engine, "env": full, "privileged": privileged, "downscale": down}


def _mean_downscale(frame: np.ndarray) -> np.ndarray:
    """The obvious alternative: float block mean via one reshape."""
    return (frame.reshape(80, 3, 80, 4).mean(axis=(1, 3)) + 0.5).astype(np.uint8)[..., None]


def main(steps: int = 300, repeats: int = 5) -> dict[str, dict[str, float]]:
    """Prints the Markdown tables and returns the raw numbers (seconds per step)."""
    results = {name: bench_task(name, steps, repeats) for name in tasks.TASK_NAMES}
    print("| task | engine steps/s | env steps/s | privileged steps/s "
          "| downscale µs | downscale / engine step |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in results.items():
        print(f"| {name} | {1 / r['engine']:,.0f} | {1 / r['env']:,.0f} | "
              f"{1 / r['privileged']:,.0f} | {r['downscale'] * 1e6:.0f} | "
              f"{r['downscale'] / r['engine']:.1%} |")
    frame = np.random.default_rng(0).integers(0, 256, (240, 320), dtype=np.uint8)
    ours = _downscale_seconds([frame] * 200)
    naive = _downscale_seconds([frame] * 200, _mean_downscale)
    print(f"\ndownscale 240×320 → 80×80: sgrl.envs.downscale {ours * 1e6:.0f} µs, "
          f"reshape().mean() {naive * 1e6:.0f} µs")
    return results


if __name__ == "__main__":
    main()
