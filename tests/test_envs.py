"""The ViZDoom environments on the real engine, headless (about 30 s on 2 cores)."""

import dataclasses
import os

import gymnasium as gym
import numpy as np
import pytest
import vizdoom as vzd
from gymnasium.utils.env_checker import check_env

from sgrl import envs, tasks

ALL = [(name, profile) for name in tasks.TASK_NAMES for profile in tasks.PROFILES]


@pytest.fixture
def make_env():
    """Like ``envs.make``, but closes every environment it made at teardown."""
    made = []

    def _make(*args, **kwargs):
        made.append(envs.make(*args, **kwargs))
        return made[-1]

    yield _make
    for env in made:
        env.close()


def _rollout(env, seed, actions):
    """Resets with ``seed`` and plays ``actions`` (stopping at the end); returns frames, rewards."""
    obs, _ = env.reset(seed=seed)
    frames, rewards = [obs], []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(int(a))
        frames.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.stack(frames), np.array(rewards)


def _noop_episode(env, seed=0):
    """Plays no-ops until the episode ends; returns the last (terminated, truncated, info)."""
    env.reset(seed=seed)
    while True:
        _, _, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            return terminated, truncated, info


# --- task table ------------------------------------------------------------------------


def test_paper_names_resolve_to_the_same_tasks():
    for paper, name in tasks.PAPER_NAMES.items():
        for profile in tasks.PROFILES:
            assert tasks.get_task(paper, profile) == tasks.get_task(name, profile)
    assert set(tasks.PAPER_NAMES.values()) == set(tasks.TASK_NAMES)


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_vizdoom_profile_is_the_stock_cfg(name):
    task = tasks.get_task(name, "vizdoom")
    game = vzd.DoomGame()  # loading a .cfg does not start the engine
    game.load_config(os.path.join(vzd.scenarios_path, f"{task.scenario}.cfg"))
    assert game.get_doom_skill() == task.skill
    assert game.get_episode_timeout() == task.timeout
    assert game.get_episode_start_time() == task.start_time
    assert [b.name for b in game.get_available_buttons()] == list(task.buttons)
    assert game.get_living_reward() == pytest.approx(task.living_reward)
    assert game.get_death_penalty() == pytest.approx(task.death_penalty)
    assert game.get_game_args() == task.game_args


def test_paper_profile_is_applied_to_the_game(make_env):
    env = make_env("predict_position")
    game = env.game
    assert game.get_doom_skill() == 3
    assert game.get_episode_start_time() == 16
    assert game.get_living_reward() == pytest.approx(-0.0001)
    assert game.get_game_args() == ""  # the stock +sv_noautoaim 1 is gone
    assert [b.name for b in game.get_available_buttons()] == ["ATTACK", "TURN_RIGHT", "TURN_LEFT"]
    assert env.action_space == gym.spaces.Discrete(4)
    assert game.get_screen_format() == vzd.ScreenFormat.GRAY8
    assert tasks.get_task("corridor").buttons == (
        "ATTACK", "MOVE_RIGHT", "MOVE_LEFT", "MOVE_FORWARD", "TURN_RIGHT", "TURN_LEFT",
    )


def test_bad_names_list_the_valid_ones(make_env):
    with pytest.raises(ValueError, match="valid tasks: basic, corridor.*DoomBasic"):
        tasks.get_task("DoomBasik")
    with pytest.raises(ValueError, match="valid profiles: paper, vizdoom"):
        tasks.get_task("basic", "gym")
    with pytest.raises(ValueError, match=r"\['timeot'\].*timeout.*frame_skip.*privileged"):
        envs.make("basic", timeot=3)
    with pytest.raises(ValueError, match="valid buttons:.*MOVE_FORWARD"):
        envs.make("basic", buttons=("ATTACK", "JUMP_HIGH"))
    with pytest.raises(ValueError, match="valid tasks"):
        gym.make("sgrl/Basic-v0", task="nope")


# --- spaces, checker, registration ---------------------------------------------------


@pytest.mark.parametrize(("name", "profile"), ALL)
def test_check_env_and_shapes(make_env, name, profile):
    env = make_env(name, profile)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert env.observation_space == gym.spaces.Box(0, 255, (80, 80, 1), np.uint8)
    assert obs.shape == (80, 80, 1) and obs.dtype == np.uint8
    assert obs.std() > 1.0  # a rendered frame, not a blank one
    assert isinstance(info["doom_seed"], int)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.n - 1)
    assert obs in env.observation_space
    assert isinstance(reward, float) and terminated is False and truncated is False


def test_registered_ids(make_env):
    for env_id, name in envs.ENV_IDS.items():
        assert gym.spec(env_id).kwargs["task"] == name
    assert {"sgrl/Basic-v0", "sgrl/DoomHealthGathering-v0"} <= set(envs.ENV_IDS)
    env = gym.make("sgrl/DoomBasic-v0", timeout=8, render_mode="rgb_array")
    try:
        assert env.unwrapped.task == dataclasses.replace(tasks.get_task("basic"), timeout=8)
        env.reset(seed=0)
        assert env.render().shape == (240, 320, 3)
        _, _, _, truncated, _ = env.step(0)
        _, _, _, truncated, _ = env.step(0)
        assert truncated
    finally:
        env.close()


# --- dynamics --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["basic", "defend_center"])
def test_episode_is_a_function_of_seed_and_actions(make_env, name):
    actions = np.random.default_rng(0).integers(0, 4, size=30)
    first, second = make_env(name), make_env(name)
    frames, rewards = _rollout(first, 3, actions)
    _rollout(second, 8, actions[::-1])  # whatever ran before must not matter
    _rollout(second, 9, actions)
    frames2, rewards2 = _rollout(second, 3, actions)
    np.testing.assert_array_equal(frames, frames2)
    np.testing.assert_array_equal(rewards, rewards2)
    other, _ = _rollout(first, 4, actions)
    n = min(len(other), len(frames))
    assert not np.array_equal(other[:n], frames[:n])
    # Unseeded resets continue a reproducible sequence from the last seed.
    first.reset(seed=11)
    second.reset(seed=11)
    np.testing.assert_array_equal(first.reset()[0], second.reset()[0])


def test_frame_skip_advances_four_tics(make_env):
    env = make_env("defend_center")
    env.reset(seed=0)
    times = [env.game.get_episode_time()]
    for a in (0, 1, 2, 3):
        env.step(a)
        times.append(env.game.get_episode_time())
    assert np.diff(times).tolist() == [4, 4, 4, 4]
    env2 = make_env("defend_center", frame_skip=2)
    env2.reset(seed=0)
    start = env2.game.get_episode_time()
    env2.step(1)
    assert env2.game.get_episode_time() - start == 2


def test_truncation_on_timeout(make_env):
    env = make_env("defend_center", timeout=18)  # 4 steps of 4 tics, then one of 2
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 4
    obs, _, terminated, truncated, info = env.step(0)
    assert truncated and not terminated
    assert info["episode_length"] == 5 and info["episode_return"] == pytest.approx(0.0)
    assert obs.std() > 1.0  # a real final frame to bootstrap from
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


@pytest.mark.parametrize(
    ("name", "profile", "expected"),
    [  # no-ops until the timeout: living reward × timeout tics
        ("basic", "paper", -350.0),
        ("basic", "vizdoom", -300.0),
        ("predict_position", "paper", -0.07),
        ("predict_position", "vizdoom", -0.3),
    ],
)
def test_noop_return_is_living_reward_times_timeout(make_env, name, profile, expected):
    env = make_env(name, profile)
    terminated, truncated, info = _noop_episode(env)
    assert truncated and not terminated
    assert info["episode_return"] == pytest.approx(expected, rel=1e-6, abs=1e-9)
    assert info["episode_length"] == -(-env.task.timeout // 4)


@pytest.mark.parametrize("profile", tasks.PROFILES)
def test_health_death_is_terminal_with_penalty(make_env, profile):
    env = make_env("health", profile)
    terminated, truncated, info = _noop_episode(env)
    assert terminated and not truncated  # the acid floor kills an idle player
    played = env.game.get_episode_time() - env.task.start_time
    assert info["episode_return"] == pytest.approx(1.0 * played - 100.0)


# --- privileged state, downscale, lifecycle --------------------------------------------


def test_privileged_state(make_env):
    env = make_env("basic", privileged=True)
    env.reset(seed=5)
    state = env.privileged_state()
    assert set(state) == {"tic", "player", "variables", "objects"}
    assert set(state["player"]) == {"x", "y", "z", "angle", "vx", "vy"}
    assert state["variables"]["HEALTH"] == 100.0 and state["variables"]["AMMO2"] > 0
    (monster,) = [o for o in state["objects"] if o["name"] == "Cacodemon"]
    assert monster["visible"]
    x, y, w, h = monster["obs_box"]
    assert 0 <= x and x + w <= 80 and 0 <= y and y + h <= 80
    # Bearing and screen position agree: positive bearing means left of centre.
    centre = x + w / 2
    if abs(centre - 40) > 2:
        assert (monster["bearing"] > 0) == (centre < 40)
    env.step(1 + env.task.buttons.index("MOVE_LEFT"))
    env.step(1 + env.task.buttons.index("MOVE_LEFT"))
    assert env.privileged_state()["player"]["y"] > state["player"]["y"]  # facing east
    with pytest.raises(RuntimeError, match="privileged=True"):
        make_env("basic").privileged_state()


def test_downscale_is_the_rounded_block_mean():
    frame = np.random.default_rng(0).integers(0, 256, size=(240, 320), dtype=np.uint8)
    expected = np.floor(frame.reshape(80, 3, 80, 4).mean(axis=(1, 3)) + 0.5)
    out = envs.downscale(frame)
    assert out.shape == (80, 80, 1) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[..., 0], expected)
    with pytest.raises(ValueError):
        envs.downscale(frame[:200])


def test_close_is_idempotent_and_reset_restarts(make_env):
    env = make_env("basic")
    env.reset(seed=0)
    env.close()
    env.close()
    obs, _ = env.reset(seed=0)  # a closed (or crashed) engine is started again
    assert obs.shape == (80, 80, 1)


def test_predict_position_launcher_ignores_a_first_step_attack(make_env):
    """An engine quirk scripted experts must know (docs/envs.md): fire from step 1 on."""
    env = make_env("predict_position", privileged=True)
    attack = 1 + env.task.buttons.index("ATTACK")

    def rocket_after(press_at):
        env.reset(seed=0)
        for t in range(6):
            env.step(attack if t == press_at else 0)
        return any(o["name"] == "Rocket" for o in env.privileged_state()["objects"])

    assert not rocket_after(0)
    assert rocket_after(1)
    rocket = next(o for o in env.privileged_state()["objects"] if o["name"] == "Rocket")
    assert rocket["vx"] ** 2 + rocket["vy"] ** 2 == pytest.approx(20.0**2)


def _engines_of(directory_prefix: str = "sgrl-vizdoom-") -> set[int]:
    import psutil

    pids = set()
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any(directory_prefix in part for part in (p.info["cmdline"] or [])):
                pids.add(p.pid)
        except psutil.Error:
            continue
    return pids


@pytest.mark.slow
def test_engines_die_with_a_sigkilled_trainer(tmp_path, expert_file):
    """A real trainer, SIGKILLed alone (as the OOM killer does): its engines go too."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    import psutil

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.exp", "smoke", "--agent", "dqn", "--epochs", "50",
         "--expert", str(expert_file), "--run-dir", str(tmp_path / "run")], cwd=root,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        ours: set[int] = set()
        while time.monotonic() < deadline and len(ours) < 2:  # a training and an eval engine
            ours = {p.pid for p in psutil.Process(proc.pid).children(recursive=True)
                    if p.pid in _engines_of()}
            time.sleep(0.2)
        assert len(ours) >= 2, "the trainer's engines never started"
        dirs = {Path(arg).parent for pid in ours for arg in psutil.Process(pid).cmdline()
                if "sgrl-vizdoom-" in arg}
        assert dirs and all(d.is_dir() for d in dirs)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and ours & _engines_of():
            time.sleep(0.2)
        assert not ours & _engines_of(), "engines outlived their trainer"
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(d.exists() for d in dirs):
            time.sleep(0.2)
        assert not any(d.exists() for d in dirs), "their private directories were left"
    finally:
        if proc.poll() is None:
            proc.kill()
