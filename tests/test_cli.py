"""The command line: bad input gets a clear message and status 2, before anything is written."""

import dataclasses
from pathlib import Path

import pytest

from experiments import exp
from sgrl.config import Config, ConfigError, preset, resolve

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("argv, message", [
    (["nosuch"], "unknown preset 'nosuch'; choose one of paper, cpu, smoke"),
    (["smoke", "--task", "doom3"], "unknown task"),
    (["smoke", "--agent", "ppo"], "unknown agent 'ppo'; choose one of ours, dqn, lfd"),
    (["smoke", "--profile", "gym"], "unknown profile"),
    (["smoke", "--lr", "-0.1"], "--lr must be > 0"),
    (["smoke", "--seeds", "0"], "--seeds must be >= 1"),
    (["smoke", "--batch-size", "512"], "--batch-size must not exceed replay_capacity (256)"),
    (["smoke", "--eps-decay", "1.5"], "--eps-decay must lie in (0, 1]"),
    (["smoke", "--envs-per-seed", "0"], "--envs-per-seed must be >= 1"),
    (["smoke", "--envs-per-seed", "5"], "--steps-per-epoch must be a multiple of "
     "--envs-per-seed 5"),
    (["smoke", "--envs-per-seed", "3", "--steps-per-epoch", "30"],
     "--replay-capacity must be a multiple of --envs-per-seed 3"),
    (["smoke", "--expert", "/nonexistent/x.npz"], "make expert TASK=basic"),
    (["smoke", "--kernels", "fast"], "--kernels must be one of ('auto', 'native', 'seed', "
     "'xla')"),
    (["smoke", "--phi-norm", "batch"], "--phi-norm must be one of ('none', 'layer')"),
])
def test_bad_input_exits_2_with_a_message_and_writes_nothing(argv, message, tmp_path, capsys):
    run = tmp_path / "run"
    assert exp.main([*argv, "--run-dir", str(run)]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err
    assert not run.exists()


@pytest.mark.parametrize("argv, message", [
    (["--selfteach-steps", "0"], "--selfteach-steps must be >= 1, got 0"),
    (["--selfteach-states", "-5"], "--selfteach-states must be >= 1, got -5"),
    (["--eval-episodes", "-1"], "--eval-episodes must be >= 0, got -1"),
    (["--agents", "ours,ppo"], "unknown agent ['ppo']"),
])
def test_bad_paper_arguments_exit_2_before_any_training(argv, message, tmp_path, capsys):
    """`make paper`'s evaluation settings are refused before a dataset is collected or
    an agent trained, not after the training they would have followed."""
    from experiments import paper

    dirs = ["--root", str(tmp_path / "runs"), "--expert-dir", str(tmp_path / "experts")]
    assert paper.main(["--tasks", "basic", "--preset", "smoke", *argv, *dirs]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_resolve_fills_task_defaults_and_variants():
    cfg = resolve(Config(task="DoomCorridor", agent="ours-half-data"))
    assert (cfg.task, cfg.lr, cfg.target_period, cfg.replay_capacity) == (
        "corridor", 5e-4, 1000, 30_000)
    assert cfg.memory_keep == 0.5 and cfg.run_dir == "runs/corridor-ours-half-data-paper"
    assert resolve(Config(agent="ours-no-guidance")).beta == 0.0
    assert resolve(preset("smoke")).target_period == 10
    with pytest.raises(ConfigError, match="--keep-checkpoints must be >= 2"):
        resolve(Config(keep_checkpoints=1))


def test_readme_shows_the_api_example_that_the_tests_run():
    example = (ROOT / "docs" / "api_example.py").read_text()
    assert example in (ROOT / "README.md").read_text()


@pytest.mark.parametrize("damage, message", [
    ("truncate", "truncated"),
    ("top_k", "--top-k 100000 exceeds the"),
    ("task", "task"),
])
def test_bad_expert_data_exits_2_and_touches_nothing(damage, message, tmp_path, capsys,
                                                      expert_file):
    path = tmp_path / "expert.npz"
    data = expert_file.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncate" else data)
    argv = ["smoke", "--expert", str(path), "--run-dir", str(tmp_path / "run")]
    if damage == "top_k":
        argv += ["--top-k", "100000"]
    if damage == "task":
        argv += ["--task", "defend_center"]
    before = path.read_bytes()
    assert exp.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert path.read_bytes() == before and not (tmp_path / "run").exists()


def test_a_run_from_before_a_config_field_existed_still_resumes(tmp_path):
    """config.json of an older sgrl lacks fields added since (e.g. envs_per_seed): they
    read as their defaults, which keep the old behaviour; a real change is still refused."""
    import dataclasses
    import json

    from sgrl.runs import RunError
    from sgrl.train import prepare_run_dir

    cfg = resolve(dataclasses.replace(preset("smoke"), run_dir=str(tmp_path / "run")))
    assert prepare_run_dir(cfg) is False
    saved = tmp_path / "run" / "config.json"
    old = json.loads(saved.read_text())
    del old["envs_per_seed"], old["devices"]
    saved.write_text(json.dumps(old))
    assert prepare_run_dir(cfg) is True
    assert json.loads(saved.read_text())["envs_per_seed"] == 1  # rewritten in full
    with pytest.raises(RunError, match="envs_per_seed: 1 -> 2"):
        prepare_run_dir(dataclasses.replace(cfg, envs_per_seed=2))


@pytest.mark.parametrize("target, var", [
    ("exp", "TASK=nosuchtask"), ("exp", "AGENT=ppo"), ("exp", "PRESET=nosuch"),
    ("exp", "PROFILE=gym"), ("exp", "SEEDS=0"), ("exp", "ENVS_PER_SEED=3"),
    ("exp", "EXPERT=nosuch"), ("expert", "TASK=nosuchtask"), ("paper", "TASK=nosuch"),
    ("study", "STAGE=nosuch"), ("study", "ARGS=--arms nosuch"), ("bench", "ARGS=nosuch"),
])
def test_bad_values_through_make_get_the_clis_one_line_error(target, var, tmp_path):
    """`make <target> VAR=bad` ends in `error: …` (status 2 from the CLI), no traceback,
    and the run directory it would use is never created."""
    import os
    import re
    import subprocess

    run = tmp_path / "run"
    # Under `make test ARGS=...` the outer make hands its command-line variables down
    # (MAKEFLAGS, and the environment): the target must see only `var`, and the same
    # install (PYTHON, EXTRAS).
    run_vars = set(re.findall(r"^(\w+)\s*\?=", (ROOT / "Makefile").read_text(), re.M))
    drop = run_vars - {"PYTHON", "EXTRAS"} | {"MAKEFLAGS", "MFLAGS", "MAKELEVEL"}
    env = {k: v for k, v in os.environ.items() if k not in drop}
    proc = subprocess.run(["make", "-s", target, var, f"RUN={run}"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert "Error 2" in proc.stderr  # make reports the CLI's status 2
    assert not run.exists()


def test_every_method_choice_reaches_the_learner_with_one_default():
    """Each method field is defined once (`choices.Method`), and both `Config` (the command
    line, config.json) and `LearnerConfig` take it from there; the learner's other
    fields are the task's protocol and its backend's."""
    import dataclasses

    from sgrl import learner
    from sgrl.choices import Method
    from sgrl.runs import LEARNER_FIELDS, learner_config

    method = {f.name for f in dataclasses.fields(Method)}
    assert issubclass(Config, Method) and issubclass(learner.LearnerConfig, Method)
    for cls in (Config, learner.LearnerConfig):  # inherited, never redefined
        assert not method & set(vars(cls).get("__annotations__", {})), cls
    l_fields = {f.name for f in dataclasses.fields(learner.LearnerConfig)}
    backend = {"head", "num_actions", "eps", "backend"}
    assert l_fields - backend == set(LEARNER_FIELDS) == method | {"lr", "target_period"}
    over = dict(similarity="l2", subgoal="constant", tpg_return="task", tpg_baseline=True,
                tpg_weight=0.25, huber_delta=None, hidden=32, key_dim=8, value_dim=4,
                top_k=3, guidance_scale="reward", beta=0.1, guidance_space="pixels",
                imitation_weight=0.5, margin=0.4, imitation_decay=300,
                shaping_weight=0.3)
    lcfg = learner_config(resolve(dataclasses.replace(preset("smoke"), **over)), 4)
    assert {k: getattr(lcfg, k) for k in over} == over
    with pytest.raises(ConfigError, match="--similarity must be one of"):
        resolve(Config(similarity="cosine"))
    with pytest.raises(ConfigError, match="--imitation-decay must be >= 0"):
        resolve(Config(agent="beyond-idm", imitation="idm", imitation_decay=-1))
    with pytest.raises(ConfigError, match="--imitation-gate must lie in"):
        resolve(Config(agent="beyond-idm", imitation="idm", imitation_gate=1.0))
    with pytest.raises(ConfigError, match="--imitation-gate gates the inverse model"):
        resolve(Config(agent="dqn", imitation_gate=0.5))
    gated = resolve(Config(agent="beyond-idm", imitation="idm", imitation_gate=0.25))
    with pytest.raises(ConfigError, match="--imitation-gate 0.25 must exceed 1/4"):
        learner_config(gated, 4)  # a uniform μ gives each of 4 actions 1/4
    assert learner_config(gated, 7).imitation_gate == 0.25  # corridor's 7 actions


def test_a_config_is_resolved_and_checked_without_importing_jax(tmp_path):
    """sgrl.config (and sgrl.choices under it) is pure data: a fresh interpreter resolves
    and checks a config, and `make exp`'s `--check` and its refusals run, without
    importing JAX, so they answer in about a second. The trainer names its backend itself."""
    import subprocess
    import sys

    run = tmp_path / "run"
    code = ("import sys\n"
            "from sgrl.config import Config, resolve\n"
            "cfg = resolve(Config(task='corridor'))\n"
            "assert cfg.memory_refresh is None and cfg.lr == 5e-4\n"
            "assert resolve(Config(), backend='gpu').memory_refresh == 1\n"
            "assert resolve(Config(), backend='cpu').memory_refresh == 0\n"
            "from experiments import exp\n"
            f"assert exp.main(['smoke', '--check', '--run-dir', {str(run)!r}]) == 0\n"
            f"assert exp.main(['smoke', '--lr', '-1', '--run-dir', {str(run)!r}]) == 2\n"
            "assert not {'jax', 'flax', 'optax'} & set(sys.modules), sorted(sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "--lr must be > 0" in proc.stderr
    assert not run.exists()


def test_an_agent_is_one_entry_of_the_registry():
    """Each agent's head and fixed fields come from its registry entry alone; what it
    sums and needs follows from its head and its resolved choices."""
    from sgrl import agents
    from sgrl.config import AGENTS, head

    assert AGENTS == tuple(agents.REGISTRY) and len(set(AGENTS)) == len(AGENTS)
    for name, entry in agents.REGISTRY.items():
        cfg = resolve(Config(agent=name, beta=0.3))
        assert head(name) == entry.head and entry.summary, name
        assert all(getattr(cfg, k) == v for k, v in entry.overrides.items()), name
        terms, need = agents.loss_terms(entry.head, cfg), agents.needs(entry.head, cfg)
        assert terms[0] in ("td", "bc") and set(need) <= set(agents.NEEDS), name
    dqfd = resolve(Config(agent="dqfd-idm"))
    assert agents.loss_terms("q", dqfd) == ("td", "idm", "margin")
    assert agents.needs("q", dqfd) == {"expert_states", "inverse_model"}
    assert agents.needs("q", resolve(Config(agent="dqn"))) == frozenset()
    assert agents.needs("factorized", resolve(Config(agent="ours"))) >= {"memory"}
    assert agents.needs("policy", resolve(Config(agent="lfd"))) >= {"expert_actions"}
    # An arm of the study is an agent: its config is the base's plus its own fields.
    frozen = resolve(Config(agent="ours-frozen"))
    assert frozen.tpg_weight == 0.0 and frozen.agent == "ours-frozen"
    assert dataclasses.replace(frozen, agent="ours", tpg_weight=1.0, run_dir="") == \
        dataclasses.replace(resolve(Config(agent="ours")), run_dir="")
    assert resolve(Config(agent="beyond-pixels")).similarity == "pixels"
    assert resolve(Config(agent="ours", beta=0.3)).beta == 0.3
    assert resolve(Config(agent="beyond-idm")).imitation == "idm"
    with pytest.raises(ConfigError, match="--imitation 'idm' needs an agent with a Q head"):
        resolve(Config(agent="ours", imitation="idm"))
    assert resolve(Config(agent="beyond-disc")).shaping == "disc"
    with pytest.raises(ConfigError, match="--shaping 'disc' needs an agent with a Q head"):
        resolve(Config(agent="ours-no-guidance", shaping="disc"))
    with pytest.raises(ConfigError, match="unknown agent 'nosuch'; choose one of ours, dqn"):
        resolve(Config(agent="nosuch"))
    assert resolve(Config(agent="dqfd-idm-quarter")).imitation_pairs == 0.25
    with pytest.raises(ConfigError, match="--imitation-pairs must lie in"):
        resolve(Config(agent="dqfd-idm", imitation_pairs=0.0))
    with pytest.raises(ConfigError, match="--imitation-trust weighs the inverse model"):
        resolve(Config(agent="dqn", imitation_trust="kappa"))
    with pytest.raises(ConfigError, match="--value-filter filters the inverse model"):
        resolve(Config(agent="dqn", value_filter=1.0))
    with pytest.raises(ConfigError, match="--shaping-weight must be >= 0"):
        resolve(Config(agent="beyond-disc", shaping_weight=-1.0))
