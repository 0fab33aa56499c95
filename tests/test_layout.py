"""The import rule of docs/interfaces.md ("Who imports whom"), on every import statement.

Module-level and function-local imports alike: a function-local import is still an
edge, and a cycle hidden in a function is still a cycle.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# docs/interfaces.md's layers as one order: a module imports only modules before it.
# A package's __init__ is its own name ("kernels"), its modules are "kernels.native" etc.
ORDER = ("tasks", "choices", "agents", "batch", "epoch", "seeding", "allocator", "reaper",
         "checkpoint", "logs", "networks", "subgoals", "losses", "learner",
         "kernels.native", "kernels.convs", "kernels", "kernels.__main__", "config",
         "parallel", "compiled", "datasets", "envs", "scripted", "replay", "actors",
         "runs", "evaluation", "selfteach", "experts", "train")
METHOD = ("networks", "subgoals", "losses", "learner")
METHOD_THIRD_PARTY = {"jax", "flax", "optax", "chex", "numpy"}


def _imports(path: Path, package: str) -> set[str]:
    """Every module that ``path`` imports, as dotted names (relative imports resolved)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([package, base]).strip(".")
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)  # `from sgrl import x`
    return out


def _modules() -> dict[str, Path]:
    """sgrl's modules by ORDER's names: "train", "kernels" (an __init__), "kernels.native"."""
    out = {}
    for path in sorted((ROOT / "sgrl").rglob("*.py")):
        parts = path.relative_to(ROOT / "sgrl").with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts:
            out[".".join(parts)] = path
    return out


def _module_of(name: str) -> str | None:
    """The ORDER module an imported dotted name lands in (the longest one that prefixes it)."""
    parts = name.split(".")[1:] if name.startswith("sgrl.") else []
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in ORDER:
            return ".".join(parts[:i])
    return None


def _sgrl_edges() -> dict[str, set[str]]:
    edges = {}
    for name, path in _modules().items():
        package = ".".join(["sgrl", *name.split(".")[:-1 if path.stem != "__init__" else None]])
        targets = {_module_of(n) for n in _imports(path, package)} - {None, name}
        # A module's own packages are imported before it runs: no edge to them.
        edges[name] = {t for t in targets if not name.startswith(t + ".")}
    return edges


def test_every_sgrl_module_has_a_place_in_the_layers():
    modules = set(_modules())
    assert modules == set(ORDER), (
        f"add {sorted(modules - set(ORDER))} to ORDER here and to docs/interfaces.md "
        f"(or drop {sorted(set(ORDER) - modules)})")


def test_sgrl_imports_go_down_the_layers_only():
    rank = {m: i for i, m in enumerate(ORDER)}
    up = [f"sgrl.{m} imports sgrl.{t}" for m, targets in _sgrl_edges().items()
          for t in sorted(targets) if rank[t] >= rank[m]]
    assert not up, "imports against docs/interfaces.md's layers: " + "; ".join(up)


def test_the_library_never_imports_experiments_and_the_method_no_machine():
    for path in (ROOT / "sgrl").rglob("*.py"):
        names = _imports(path, "sgrl")
        assert not any(n.split(".")[0] == "experiments" for n in names), path
        if path.stem in METHOD:
            third = {n.split(".")[0] for n in names} - {"sgrl", "__future__"}
            stdlib = {n for n in third if n in __import__("sys").stdlib_module_names}
            assert third - stdlib <= METHOD_THIRD_PARTY, (path, third - stdlib)


def test_experiments_import_each_other_without_cycles():
    edges = {}
    for path in (ROOT / "experiments").glob("*.py"):
        names = _imports(path, "experiments")
        edges[path.stem] = {n.split(".")[1] for n in names
                            if n.startswith("experiments.") and len(n.split(".")) > 1}
    edges = {m: {t for t in ts if t in edges and t != m} for m, ts in edges.items()}
    done, path = set(), []

    def visit(m):
        assert m not in path, "import cycle: " + " -> ".join([*path[path.index(m):], m])
        if m in done:
            return
        path.append(m)
        for t in sorted(edges[m]):
            visit(t)
        path.pop()
        done.add(m)

    for m in sorted(edges):
        visit(m)


def test_the_replay_imports_no_jax():
    """The NumPy replay and the types it shares with the learner load without JAX."""
    import subprocess
    import sys

    code = ("import sys; import sgrl.replay, sgrl.batch; "
            "bad = [m for m in ('jax', 'flax', 'optax', 'chex') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_one_training_step_calls_down_the_layers_only(tmp_path, expert_file):
    """Following environment steps of a real run (`ours`: acting, guidance, the replay,
    the memory refresh, updates, an epoch's end) from frame to replay to update to
    metrics, every call from one sgrl module into another goes down ORDER: no module
    calls back into one above it (a callback handed down counts as a call up)."""
    import dataclasses
    import sys

    from sgrl import parallel
    from sgrl.config import preset, resolve
    from sgrl.logs import MetricsLog
    from sgrl.train import Run

    spe = 24
    cfg = resolve(dataclasses.replace(
        preset("smoke"), agent="ours", expert=str(expert_file), steps_per_epoch=spe,
        memory_refresh=4, run_dir=str(tmp_path / "run")), backend=parallel.backend())
    rank = {m: i for i, m in enumerate(ORDER)}

    def module(frame) -> str | None:
        name = frame.f_globals.get("__name__", "")
        return _module_of(name) if name.startswith("sgrl.") else None

    calls: dict[tuple[str, str], str] = {}

    def profile(frame, event, arg):
        if event != "call" or (callee := module(frame)) is None:
            return
        caller = frame.f_back
        while caller is not None and module(caller) is None:  # (through jax, numpy, ...)
            caller = caller.f_back
        if caller is not None and module(caller) != callee:
            calls.setdefault((module(caller), callee), frame.f_code.co_name)

    run = Run(cfg)
    try:
        run.actor.start()
        log = MetricsLog(run.run_dir, resume_epoch=0)
        for epoch in range(2):  # epoch 0 compiles everything; epoch 1's end is followed
            run.refresh_memory()
            for t in range(spe):
                if epoch == 1 and t == spe - 4:
                    sys.setprofile(profile)
                run.collect()
                run.learn()
            try:
                lines = run.finish_epoch(epoch, 0.0, 0.0, log)
            finally:
                sys.setprofile(None)
    finally:
        run.close()
    assert lines and run.updates > 0
    edges = set(calls)
    # The path the docs describe is the one taken.
    for edge in [("train", "actors"), ("actors", "envs"), ("evaluation", "compiled"),
                 ("actors", "replay"), ("train", "replay"), ("train", "compiled"),
                 ("train", "evaluation"), ("train", "logs")]:
        assert edge in edges, f"{edge} not taken: {sorted(edges)}"
    up = [f"sgrl.{a} calls sgrl.{b}.{calls[a, b]}" for a, b in sorted(edges)
          if rank[b] >= rank[a]]
    assert not up, "calls against docs/interfaces.md's layers: " + "; ".join(up)


def test_the_docs_name_every_module_in_its_layer():
    """docs/interfaces.md's numbered layers hold every module of ORDER, and ORDER never
    goes from a later layer back to an earlier one: the doc and this test say the same."""
    import re

    text = (ROOT / "docs" / "interfaces.md").read_text()
    section = text.split("## Who imports whom", 1)[1].split("\n### ", 1)[0]
    layers = re.split(r"\n(?=\d\. )", section)[1:]
    layer_of = {}
    for i, layer in enumerate(layers):
        for name in re.findall(r"`([a-z_.]+)`", layer):
            layer_of.setdefault(name, i)
    missing = [m for m in ORDER if m not in layer_of and m != "kernels.__main__"]
    assert not missing, f"docs/interfaces.md's layers do not name {missing}"
    named = [m for m in ORDER if m in layer_of]
    back = [b for a, b in zip(named, named[1:], strict=False) if layer_of[b] < layer_of[a]]
    assert not back, f"ORDER and docs/interfaces.md's layers disagree at {back}"
