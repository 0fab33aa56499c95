"""`make bench` (learner part): update, act, refresh and top-k speed, in one run.

Every number is a median over repeated timed calls after compilation; ratios are
formed from numbers measured in this same run, so they compare like with like
on a noisy shared CPU.

    python -m experiments.bench learner          # the whole table
    python -m experiments.bench_learner --quick  # fewer repetitions
    python -m experiments.bench_learner --no-grid --allocators  # skip the option grid
"""

import json
import os
import resource
import statistics
import subprocess
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sgrl import agents, allocator, kernels, learner, subgoals
from sgrl.kernels import native

B, N_PAIRS, SHAPE, N_STEP, A = 64, 10_000, (80, 80, 1), 5, 4
REPS = 5


def timeit(fn, *args, reps: int | None = None, warmup: int = 1) -> float:
    """Median seconds of ``fn(*args)`` (blocking) over ``reps`` calls after ``warmup``."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps or REPS):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def interleaved(steps: dict, reps: int | None = None) -> dict:
    """Median seconds of each callable, timed in rounds (one call of each per round).

    Interleaving makes the ratios between them robust to the slow drifts of a
    shared CPU (other jobs starting and stopping).
    """
    for fn in steps.values():
        for _ in range(2):
            jax.block_until_ready(fn())
    times = {name: [] for name in steps}
    for _ in range(reps or REPS):
        for name, fn in steps.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(ts) for name, ts in times.items()}


def make_batch(rng, lead=()) -> learner.Batch:
    def u8():
        return rng.integers(0, 256, (*lead, B, *SHAPE), dtype=np.uint8)
    f32 = np.zeros((*lead, B, N_STEP), np.float32)
    return learner.Batch(u8(), rng.integers(0, A, (*lead, B)).astype(np.int32), u8(),
                         f32 + 1.0, f32, f32, f32, u8())


def make_memory(rng, cfg) -> subgoals.Memory:
    frames = rng.integers(0, 256, (N_PAIRS + 1, *SHAPE), dtype=np.uint8)
    mem = subgoals.make_memory(frames, np.stack([np.arange(N_PAIRS), np.arange(1, N_PAIRS + 1)], 1))
    return mem.replace(cache=jnp.asarray(rng.random((N_PAIRS + 1, cfg.hidden), np.float32)))


def update_program(cfg, rng, memory, seeds: int = 0):
    """(update fn, state, batch, memory) of one seed, or vmapped over ``seeds`` > 0."""
    if seeds:
        state = jax.jit(jax.vmap(partial(learner.init, cfg=cfg)))(
            jax.random.split(jax.random.key(0), seeds))
        memory = subgoals.broadcast_seeds(memory, seeds)
        fn = jax.vmap(learner.make_update(cfg), (0, 0, subgoals.seed_axes(memory)))
        batch = make_batch(rng, (seeds,))
    else:
        state = jax.jit(partial(learner.init, cfg=cfg))(jax.random.key(0))
        fn, batch = learner.make_update(cfg), make_batch(rng)
    return fn, state, batch, memory


def update_step(cfg, options, rng, memory, seeds: int = 0):
    """A callable running one jitted update (``seeds`` > 0: vmapped over that many)."""
    fn, state, batch, memory = update_program(cfg, rng, memory, seeds)
    update = jax.jit(fn, donate_argnums=0, compiler_options=options)
    box = [state]

    def step():
        box[0], metrics = update(box[0], batch, memory)
        return metrics
    return step


def in_turn_step(cfg, options, rng, memory, seeds: int):
    """A callable running ``seeds`` single-seed updates one after another (one jit)."""
    update = jax.jit(learner.make_update(cfg), donate_argnums=0, compiler_options=options)
    states = [jax.jit(partial(learner.init, cfg=cfg))(jax.random.key(s)) for s in range(seeds)]
    batches = [make_batch(rng) for _ in range(seeds)]

    def step():
        for s in range(seeds):
            states[s], _ = update(states[s], batches[s], memory)
        return states
    return step


def update_flops(cfg, obs_hw=SHAPE[:2]) -> float:
    """FLOPs of one update counted from the layer shapes (2 per multiply-add).

    dqn: a forward on s_t, its backward (weight gradients everywhere, input gradients
    for all layers but the first), and a forward of the target network on s_{t+n}:
    each conv/dense costs 2·B·(outputs)·(fan-in) per pass. ours adds a third forward
    (φ(s_{t+1}), the TPG direction) and the extractor's matmuls: keys over the N
    pairs for the online and the target W^k, and the B × N scores of both (the
    gradient flows through the k chosen keys only: negligible). Pools, ReLUs, the
    top-k and the optimizer are not counted (memory-bound).
    """
    h, w = obs_hw
    layers = []  # (multiply-adds per example, needs input gradient)
    c_in = 1
    for i, (ch, k) in enumerate(zip((32, 32, 64), (5, 3, 2), strict=True)):
        layers.append((h * w * ch * k * k * c_in, i > 0))
        h, w, c_in = (h - 3) // 2 + 1, (w - 3) // 2 + 1, ch
    layers.append((h * w * c_in * cfg.hidden, True))
    layers.append((cfg.hidden * cfg.num_actions, True))
    fwd = sum(m for m, _ in layers)
    bwd = sum(m * (2 if dx else 1) for m, dx in layers)
    if cfg.head != "factorized":
        return 2.0 * B * (2 * fwd + bwd)
    extractor = 2 * N_PAIRS * cfg.hidden * cfg.key_dim + 2 * B * N_PAIRS * cfg.key_dim
    return 2.0 * (B * (3 * fwd + bwd) + extractor)


def peak_matmul(n: int = 2048) -> float:
    """FLOP/s of a large jitted fp32 matmul (2n³ FLOPs)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    return 2 * n**3 / timeit(f, a, reps=max(REPS, 5))


def act_latency(cfg, options, rng, memory) -> float:
    """Seconds of one batch-1 jitted act (ε = 0.05)."""
    state = jax.jit(partial(learner.init, cfg=cfg))(jax.random.key(1))
    act = jax.jit(learner.make_act(cfg), compiler_options=options)
    obs = rng.integers(0, 256, SHAPE, dtype=np.uint8)
    keys = iter(jax.random.split(jax.random.key(2), 1000))
    return timeit(lambda: act(state.params, memory, obs, next(keys), 0.05), reps=50, warmup=3)


def top_k_times(n: int, k: int = 5, queries: int = 64, dim: int = 16) -> dict[str, float]:
    """Seconds of the scores and their top-k for ``queries`` queries over n keys, by
    method: exact lax.top_k, lax.approx_max_k, and (built) sgrl's native exact top-k,
    the one ``kernels.native_top_k`` uses."""
    q = jax.random.normal(jax.random.key(4), (queries, dim))
    keys = jax.random.normal(jax.random.key(5), (n, dim))
    mask = jnp.ones(n, bool)
    scores = lambda q, keys, mask: jnp.where(mask, q @ keys.T, -jnp.inf)  # noqa: E731
    fns = {"lax.top_k": lambda *a: jax.lax.top_k(scores(*a), k),
           "lax.approx_max_k": lambda *a: jax.lax.approx_max_k(scores(*a), k,
                                                               recall_target=0.95)}
    if native.available():  # (its own scores: the masking is inside)
        fns["sgrl native (native.dot_top_k)"] = jax.vmap(
            lambda q, keys, mask: native.dot_top_k(q, keys, mask, k), (0, None, None))
    return {name: timeit(jax.jit(f), q, keys, mask, reps=20) for name, f in fns.items()}


EIGEN_CONV = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
OPTIONS = {
    "default": None,
    "eigen-conv": EIGEN_CONV,
    "no-ynn": {"xla_cpu_experimental_ynn_fusion_type": ""},
    "eigen-conv+fast-math": {**EIGEN_CONV, "xla_cpu_enable_fast_math": True},
    "eigen-conv+vec512": {**EIGEN_CONV, "xla_cpu_prefer_vector_width": 512},
}
IMPLS = ("conv", "lax+custom", "seed", "patches", "onednn")


def lcfg(agent: str, kernels_name: str = "auto", **backend) -> learner.LearnerConfig:
    """A learner config of this benchmark's A actions on ``kernels.backend(kernels_name,
    **backend)``."""
    return learner.LearnerConfig(head=agents.get(agent).head, num_actions=A,
                                 backend=kernels.backend(kernels_name, **backend))


def row(name: str, value: float, unit: str, note: str = "") -> None:
    print(f"| {name:<52} | {value:>10.3f} | {unit:<14} | {note}", flush=True)


def bench_update_grid(rng, memory):
    """dqn updates/s for encoder formulations × XLA option sets, all interleaved."""
    impls = [i for i in IMPLS if i != "onednn" or native.available()]
    configs = [(impl, opt) for impl in impls for opt in ("default", "eigen-conv")]
    configs += [("seed", opt) for opt in ("no-ynn", "eigen-conv+fast-math",
                                          "eigen-conv+vec512")]
    steps = {}
    for impl, opt in configs:
        cfg = lcfg("dqn", encoder=impl)
        steps[impl, opt] = update_step(cfg, OPTIONS[opt], rng, memory)
    table = interleaved(steps)
    for (impl, opt), t in table.items():
        row(f"dqn update, encoder={impl}, xla={opt}", 1 / t, "updates/s")
    return table


def bench_defaults(rng, memory, peak):
    """The configuration sgrl uses: updates/s, FLOP/s, act, refresh; returns key times."""
    opts = learner.compiler_options("update")
    dqn, ours = lcfg("dqn"), lcfg("ours")
    # Two groups, each interleaved: a training process runs one formulation, and timed
    # in the same rounds as XLA's (Eigen) programs the oneDNN ones ran up to 25% slower
    # (the dqn update at 13.1 updates/s there, 16.1–17.1 in the seed rows).
    times = interleaved({"dqn": update_step(dqn, opts, rng, memory),
                         "ours": update_step(ours, opts, rng, memory)})
    times |= interleaved({"dqn xla": update_step(lcfg("dqn", "seed"), opts, rng, memory),
                          "ours xla": update_step(lcfg("ours", "seed"), opts, rng, memory)})
    t_dqn, t_ours = times["dqn"], times["ours"]
    impl = kernels.resolve("auto")  # the backend dqn and ours ran on
    row("dqn update (sgrl default)", 1 / t_dqn, "updates/s",
        f"encoder={impl}, xla=learner.compiler_options('update')")
    row(f"ours update (memory of {N_PAIRS} pairs)", 1 / t_ours, "updates/s", f"encoder={impl}")
    for agent in ("dqn", "ours"):
        row(f"{agent} update, encoder=seed (XLA's convolutions)", 1 / times[f"{agent} xla"],
            "updates/s", f"default is {times[f'{agent} xla'] / times[agent]:.2f} × faster")
    flops = update_flops(dqn)
    achieved = flops / t_dqn
    row("dqn update FLOPs (from layer shapes)", flops / 1e9, "GFLOP")
    row("dqn update achieved", achieved / 1e9, "GFLOP/s", f"{achieved / peak:.1%} of peak")
    for agent in ("ours", "dqn"):
        for act_impl, opt in (("seed", "act"), ("seed", "update"), ("onednn", "update"),
                              ("patches", "act"), ("conv", "act")):
            if act_impl == "onednn" and not native.available():
                continue
            cfg = lcfg(agent, act=act_impl)
            t = act_latency(cfg, learner.compiler_options(opt), rng, memory)
            row(f"act batch-1 {agent}, encoder={act_impl}, xla={opt} options", t * 1e3, "ms")
    params = jax.jit(partial(learner.init, cfg=ours))(jax.random.key(3)).params
    chunk, ropts = learner.REFRESH_CHUNK, learner.compiler_options("refresh")
    variants = {  # name: (config, chunk, XLA options)
        f"sgrl default ({ours.backend.name})": (ours, chunk, ropts),
        "encoder=seed (XLA), chunk 256": (lcfg("ours", "seed"), 256, ropts),
        "encoder=seed (XLA), chunk 256, YNN": (lcfg("ours", "seed"), 256, None)}
    if impl == "native":
        variants[f"encoder=onednn, fp32 products, chunk {chunk}"] = (
            lcfg("ours", refresh_math="fp32"), chunk, ropts)
        variants["encoder=onednn, bf16 products, chunk 512"] = (ours, 512, ropts)
    fns = {name: partial(jax.jit(learner.make_refresh(cfg, c), compiler_options=o), params,
                         memory) for name, (cfg, c, o) in variants.items()}
    times = interleaved(fns, reps=3)
    for name, t in times.items():
        row(f"refresh {N_PAIRS + 1} frames, {name}", t, "s", f"= {t / t_ours:.1f} ours updates")
    return t_dqn, t_ours, achieved, next(iter(times.values()))


def bytes_per_seed_update(cfg, options, rng, memory,
                          seeds: int) -> tuple[float, float, float]:
    """XLA's cost analysis of the update: (bytes accessed, temp bytes) per seed, and
    the seconds its trace and compile took.

    ``seeds`` = 0 is the single-seed program; otherwise the vmapped one, divided
    by the seed count. Compiles only; nothing is run.
    """
    fn, state, batch, memory = update_program(cfg, rng, memory, seeds)
    start = time.perf_counter()
    compiled = jax.jit(fn, compiler_options=options).lower(state, batch, memory).compile()
    seconds = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    n = max(seeds, 1)
    return cost["bytes accessed"] / n, compiled.memory_analysis().temp_size_in_bytes / n, seconds


SEED_VARIANTS = (  # (label, LearnerConfig overrides, seed counts)
    ("dqn, seed_vmap=auto", {}, (1, 2, 5)),
    ("dqn, seed_vmap=loop", {"seed_vmap": "loop"}, (5,)),
    # Why "auto" keeps "loop" on XLA's convolutions: in a loop body they lose their fast
    # path (~50× slower; this row takes ~2 minutes).
    ("dqn, seed_vmap=map, encoder=seed", {"seed_vmap": "map", "encoder": "seed"}, (2,)),
    ("ours, seed_vmap=auto", {"agent": "ours"}, (5,)),
    ("ours, seed_vmap=batched", {"agent": "ours", "seed_vmap": "batched"}, (5,)),
    ("dqn, seed_vmap=batched, encoder=seed", {"seed_vmap": "batched", "encoder": "seed"},
     (2, 5)),
    ("dqn, seed_vmap=batched, encoder=patches",
     {"seed_vmap": "batched", "encoder": "patches"}, (5,)),
    ("dqn, seed_vmap=batched, encoder=lax+custom",
     {"seed_vmap": "batched", "encoder": "lax+custom"}, (2,)),
)


def bench_seeds(rng, memory):
    """Seed-updates/s for S = 1, 2, 5 vmapped vs in turn; returns {S: (vmap, turn)}.

    The returned times are sgrl's default (dqn, ``seed_vmap="auto"``: "map" on the
    native kernels, "loop" on XLA's); the other rows are the formulations it was
    chosen over.
    """
    opts = learner.compiler_options("update")
    out = {}
    for label, over, seeds in SEED_VARIANTS:
        over = dict(over)
        cfg = lcfg(over.pop("agent", "dqn"), **over)
        label = label.replace("auto", f"auto ({cfg.backend.seed_vmap})")
        for s in seeds:
            times = interleaved({"vmap": update_step(cfg, opts, rng, memory, seeds=s),
                                 "turn": in_turn_step(cfg, opts, rng, memory, s)})
            t_vmap, t_turn = times["vmap"], times["turn"]
            row(f"{s} seeds, {label}: vmapped", s / t_vmap, "seed-updates/s")
            row(f"{s} seeds, {label}: in turn", s / t_turn, "seed-updates/s",
                f"vmapped/in-turn = {t_turn / t_vmap:.2f}")
            if not over:
                out[s] = (t_vmap, t_turn)
    # On XLA's convolutions and pools: the cost analysis cannot see into FFI calls.
    one, temp_one, secs = bytes_per_seed_update(lcfg("dqn", "seed"), opts, rng, memory, 0)
    row("dqn update, encoder=seed, bytes accessed per seed: 1 seed", one / 1e9, "GB",
        f"XLA cost analysis; temp {temp_one / 2**20:.0f} MiB; compiled in {secs:.1f} s")
    for mode in ("loop", "batched"):
        cfg = lcfg("dqn", "seed", seed_vmap=mode)
        five, temp_five, secs = bytes_per_seed_update(cfg, opts, rng, memory, 5)
        row(f"dqn update, encoder=seed, bytes per seed: 5 vmapped, seed_vmap={mode}", five / 1e9,
            "GB", f"{five / one:.2f} × one seed; temp {temp_five / 2**20:.0f} MiB per seed; "
            f"compiled in {secs:.1f} s")
    return out


def _allocator_child() -> None:
    """One process's dqn update times and minor page faults per update, as JSON."""
    rng = np.random.default_rng(0)
    cfg = lcfg("dqn")
    step = update_step(cfg, learner.compiler_options("update"), rng, make_memory(rng, cfg))
    for _ in range(3):
        jax.block_until_ready(step())
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    times = []
    for _ in range(REPS):
        t = time.perf_counter()
        jax.block_until_ready(step())
        times.append(time.perf_counter() - t)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    print(json.dumps({"allocator": allocator.active(), "times": times,
                      "faults_per_update": faults / REPS}))


def bench_allocators(rounds: int = 2) -> dict:
    """dqn update under glibc's malloc and under mimalloc (``sgrl.allocator``).

    An allocator is fixed when a process starts, so each is timed in fresh
    processes, alternated over ``rounds`` so that drifts of a shared CPU hit
    both. Returns {allocator: median seconds per update}.
    """
    base = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "MIMALLOC_PURGE_DELAY")}
    envs = {"system": {**base, "SGRL_ALLOCATOR": "system"},
            "mimalloc": {**base, **allocator.environ(base)}}
    if not envs["mimalloc"].get("LD_PRELOAD"):
        row("dqn update, allocator=mimalloc", float("nan"), "updates/s",
            "cmeel-mimalloc is not installed")
        return {}
    times, faults = {n: [] for n in envs}, {n: [] for n in envs}
    for _ in range(rounds):
        for name, env in envs.items():
            out = subprocess.run([sys.executable, "-m", "experiments.bench_learner",
                                  "--allocator-child", *(["--quick"] if REPS == 3 else [])],
                                 env=env, capture_output=True, text=True, check=True)
            res = json.loads(out.stdout.strip().splitlines()[-1])
            if res["allocator"] != name:
                raise RuntimeError(f"asked for {name}, the child ran under {res['allocator']}")
            times[name] += res["times"]
            faults[name].append(res["faults_per_update"])
    med = {n: statistics.median(ts) for n, ts in times.items()}
    for name in envs:
        note = f"{statistics.median(faults[name]):,.0f} minor page faults per update"
        if name == "mimalloc":
            note += f"; {med['system'] / med['mimalloc']:.2f} × system"
        row(f"dqn update, allocator={name} (fresh processes)", 1 / med[name], "updates/s", note)
    return med


def main(argv: list[str] | None = None) -> None:
    global REPS
    argv = sys.argv[1:] if argv is None else argv
    REPS = 3 if "--quick" in argv else REPS
    if "--allocator-child" in argv:
        _allocator_child()
        return
    rng = np.random.default_rng(0)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, "
          f"{jax.device_count()} device(s), batch {B}, frames {SHAPE}; median of {REPS}; "
          f"allocator {allocator.active()}")
    print(f"| {'measurement':<52} | {'value':>10} | {'unit':<14} | note")
    memory = make_memory(rng, learner.LearnerConfig())
    peak = peak_matmul()
    row("fp32 matmul 2048×2048 (jitted)", peak / 1e9, "GFLOP/s", "peak reference")
    if "--allocators" in argv or "--no-grid" not in argv:
        bench_allocators()
    if "--no-grid" not in argv:
        bench_update_grid(rng, memory)
    t_dqn, t_ours, achieved, t_refresh = bench_defaults(rng, memory, peak)
    for n in (10_000, 100_000):
        for name, t in top_k_times(n).items():
            row(f"top-5 of N={n}, 64 queries × 16: {name}", t * 1e3, "ms")
    seeds = bench_seeds(rng, memory)
    t_vmap5, t_turn5 = seeds[5]
    flop_ratio = update_flops(lcfg("ours")) / update_flops(lcfg("dqn"))
    print("\ntargets (ratios from this run):")
    for name, ok, value in [
        (f"ours update ≤ 1.25 × dqn update (their FLOP ratio: {flop_ratio:.3f})",
         t_ours <= 1.25 * t_dqn, t_ours / t_dqn),
        ("dqn update ≥ 50% of peak fp32", achieved >= 0.5 * peak, achieved / peak),
        ("refresh (10k pairs) ≤ 20 ours updates", t_refresh <= 20 * t_ours, t_refresh / t_ours),
        ("5 seeds vmapped ≥ 5 in turn", t_vmap5 <= t_turn5, t_turn5 / t_vmap5),
    ]:
        print(f"  [{'met' if ok else 'NOT met'}] {name}: {value:.2f}")


if __name__ == "__main__":
    main()
