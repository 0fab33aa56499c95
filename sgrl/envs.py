"""ViZDoom tasks as Gymnasium environments: 80×80 gray frames, frame-skip 4, per-episode seeds.

``DoomEnv`` runs one ``vizdoom.DoomGame`` headless (no window, no sound) and
exposes it as ``gymnasium.Env``:

- observation ``Box(0, 255, (80, 80, 1), uint8)``: the engine renders GRAY8 at
  320×240 and each 4-wide × 3-high block is area-averaged (``downscale``);
- actions ``Discrete(len(task.buttons) + 1)``: 0 is the no-op, ``i > 0`` holds
  ``task.buttons[i - 1]`` for the ``frame_skip`` tics of the step; rewards of
  the tics are summed;
- ``terminated`` when the game ends (death, goal), ``truncated`` when the
  task's timeout is reached; the two are never both true;
- ``reset(seed=s)`` seeds the Gymnasium RNG and draws the engine seed from it,
  so an episode is a deterministic function of (seed, actions) whatever ran
  before in this process or another.

Importing this module registers ``sgrl/Basic-v0``, ``sgrl/Corridor-v0``,
``sgrl/DefendCenter-v0``, ``sgrl/Health-v0``, ``sgrl/PredictPosition-v0`` and the
paper's names (``sgrl/DoomBasic-v0``, …) with Gymnasium. See docs/envs.md.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
from typing import Any

import gymnasium as gym
import numpy as np
import vizdoom as vzd

from sgrl import reaper
from sgrl.tasks import PAPER_NAMES, TASK_NAMES, Task, get_task, task_fields

__all__ = [
    "ENGINE_ERRORS",
    "ENV_IDS",
    "ENV_OPTIONS",
    "OBS_SHAPE",
    "PRIVILEGED_VARIABLES",
    "DoomEnv",
    "downscale",
    "make",
    "resolve_task",
]

OBS_SHAPE = (80, 80, 1)
# 320×240 is the smallest ViZDoom resolution that both 80s divide (blocks of
# 3 rows × 4 columns), so every output pixel averages exactly 12 whole pixels.
SCREEN_RESOLUTION = vzd.ScreenResolution.RES_320X240
SCREEN_SHAPE = (240, 320)
ENV_OPTIONS = ("frame_skip", "privileged", "render_mode")
PRIVILEGED_VARIABLES = (
    "HEALTH", "ARMOR", "AMMO2", "SELECTED_WEAPON", "SELECTED_WEAPON_AMMO", "ATTACK_READY",
    "KILLCOUNT", "HITCOUNT", "HITS_TAKEN", "DAMAGECOUNT", "DAMAGE_TAKEN", "ITEMCOUNT", "DEAD",
)
_PLAYER_NAME = "DoomPlayer"
ENGINE_ERRORS = (
    vzd.ViZDoomUnexpectedExitException, vzd.ViZDoomIsNotRunningException,
    vzd.ViZDoomErrorException, vzd.MessageQueueException, vzd.SharedMemoryException,
)
"""What the engine raises when its process died or hung up; `sgrl.actors` restarts on these."""


def downscale(frame: np.ndarray, size: int = 80) -> np.ndarray:
    """Area-averages a gray frame to ``size × size`` (round half up).

    Sums whole rows first, then column groups, as in-place uint16 adds on
    strided views: about 4× faster than ``reshape(...).mean`` and exact.

    Args:
        frame: u8[H, W] with H and W multiples of ``size`` (e.g. [240, 320]).
        size: output side length.

    Returns:
        u8[size, size, 1].
    """
    h, w = frame.shape
    bh, bw = h // size, w // size
    if bh * size != h or bw * size != w:
        raise ValueError(f"frame {frame.shape} is not a whole multiple of {size}")
    rows = frame.reshape(size, bh, w)
    acc = rows[:, 0].astype(np.uint16)  # [size, W]; 12 × 255 fits in uint16
    for i in range(1, bh):
        acc += rows[:, i]
    cols = acc.reshape(size, size, bw)
    out = cols[..., 0].copy()  # [size, size]
    for j in range(1, bw):
        out += cols[..., j]
    out += (bh * bw) // 2
    out //= bh * bw
    return out.astype(np.uint8)[..., None]


def resolve_task(task: str | Task, profile: str = "paper", **overrides: Any) -> Task:
    """Builds the task an environment runs: a table entry with fields overridden.

    Args:
        task: a name (``TASK_NAMES`` or a paper name) or a ``Task``.
        profile: ``"paper"`` or ``"vizdoom"``; ignored when ``task`` is a ``Task``.
        **overrides: ``Task`` fields to replace, e.g. ``timeout=20``.

    Returns:
        The resulting ``Task``.

    Raises:
        ValueError: for an unknown task, profile or field; lists the valid ones.
    """
    base = task if isinstance(task, Task) else get_task(task, profile)
    unknown = sorted(set(overrides) - set(task_fields()))
    if unknown:
        valid = ", ".join((*task_fields(), *ENV_OPTIONS))
        raise ValueError(f"unknown override(s) {unknown}; valid overrides: {valid}")
    if "buttons" in overrides:
        overrides["buttons"] = tuple(overrides["buttons"])
    return dataclasses.replace(base, **overrides)


def _button(name: str) -> vzd.Button:
    """The ViZDoom button called ``name``; ValueError if there is none."""
    button = getattr(vzd.Button, name, None)
    if not isinstance(button, vzd.Button):
        valid = ", ".join(vzd.Button.__members__)
        raise ValueError(f"unknown ViZDoom button {name!r}; valid buttons: {valid}")
    return button


def _action_table(num_buttons: int) -> list[list[float]]:
    """Button vectors for each discrete action: row 0 all zeros, row i one-hot at i − 1."""
    eye = np.eye(num_buttons + 1, num_buttons, k=-1)  # [A, num_buttons]
    return eye.tolist()


def _apply_task(game: vzd.DoomGame, task: Task) -> None:
    """Sets the task's settings on a game whose ``.cfg`` file is already loaded."""
    game.set_doom_skill(task.skill)
    # The episode end at the timeout is decided in DoomEnv.step, one tic before
    # the engine's own, so that the truncating step still has a frame to
    # bootstrap from (the engine returns no state once it ends an episode).
    game.set_episode_timeout(task.timeout + 1 if task.timeout > 0 else 0)
    game.set_episode_start_time(task.start_time)
    game.set_available_buttons([_button(b) for b in task.buttons])
    game.set_living_reward(task.living_reward)
    game.set_death_penalty(task.death_penalty)
    game.set_render_hud(task.render_hud)
    game.set_game_args(task.game_args)


def _bearing(dx: float, dy: float, angle: float) -> float:
    """Degrees to turn from heading ``angle`` to face (dx, dy), in [−180, 180); + is left."""
    return (math.degrees(math.atan2(dy, dx)) - angle + 180.0) % 360.0 - 180.0


def _object_entry(obj: Any, label: Any, player: dict[str, float]) -> dict[str, Any]:
    """One object of ``privileged_state()['objects']`` (see ``DoomEnv.privileged_state``)."""
    dx, dy = obj.position_x - player["x"], obj.position_y - player["y"]
    box = obs_box = None
    if label is not None:
        box = (label.x, label.y, label.width, label.height)
        sy, sx = SCREEN_SHAPE[0] / OBS_SHAPE[0], SCREEN_SHAPE[1] / OBS_SHAPE[1]
        obs_box = (label.x / sx, label.y / sy, label.width / sx, label.height / sy)
    return {
        "id": obj.id, "name": obj.name,
        "x": obj.position_x, "y": obj.position_y, "z": obj.position_z, "angle": obj.angle,
        "vx": obj.velocity_x, "vy": obj.velocity_y, "vz": obj.velocity_z,
        "distance": math.hypot(dx, dy), "bearing": _bearing(dx, dy, player["angle"]),
        "visible": label is not None, "box": box, "obs_box": obs_box,
    }


class DoomEnv(gym.Env):
    """A ViZDoom task as a Gymnasium environment (see the module docstring).

    Args:
        task: a task name (``sgrl.tasks.TASK_NAMES`` or a paper name such as
            ``"DoomBasic"``) or a ``sgrl.tasks.Task``.
        profile: ``"paper"`` (gym-doom 2017 settings) or ``"vizdoom"`` (stock).
        privileged: enable labels, objects and game variables for
            ``privileged_state()`` (scripted experts only; costs engine time).
        frame_skip: tics per agent step; the action is held on all of them.
        render_mode: ``None`` or ``"rgb_array"`` (the 240×320 engine frame, gray
            replicated to 3 channels).
        **overrides: ``Task`` fields to replace, e.g. ``timeout=20``.

    Attributes:
        task: the ``Task`` being run (with overrides applied).
        game: the underlying ``vizdoom.DoomGame``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 35}

    def __init__(
        self,
        task: str | Task = "basic",
        profile: str = "paper",
        *,
        privileged: bool = False,
        frame_skip: int = 4,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self.task = resolve_task(task, profile, **overrides)
        if int(frame_skip) < 1:
            raise ValueError(f"frame_skip must be >= 1, got {frame_skip}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} not in {self.metadata['render_modes']}")
        self.profile = profile
        self.privileged = bool(privileged)
        self.frame_skip = int(frame_skip)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 35 / self.frame_skip}
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)
        self.action_space = gym.spaces.Discrete(len(self.task.buttons) + 1)
        self._actions = _action_table(len(self.task.buttons))
        self.game: vzd.DoomGame | None = None
        self._tmpdir: str | None = None
        self._state = None  # last vizdoom.GameState with a frame
        self._obs = np.zeros(OBS_SHAPE, np.uint8)
        self._done = True
        self._tics = self._steps = 0
        self._return = 0.0
        self._start_game()

    def _start_game(self) -> None:
        """Builds and starts a fresh DoomGame for ``self.task``; also used to restart one."""
        if self.game is not None:
            self.game.close()
            reaper.forget(self._tmpdir)
        # A private ini per game: ZDoom writes its cvars back into the ini on
        # close and reads them on start, so a shared ./_vizdoom.ini would let one
        # run's settings leak into the next (and litter the working directory).
        if self._tmpdir is None:
            self._tmpdir = tempfile.mkdtemp(prefix="sgrl-vizdoom-")
        game = vzd.DoomGame()
        game.load_config(os.path.join(vzd.scenarios_path, f"{self.task.scenario}.cfg"))
        _apply_task(game, self.task)
        game.set_doom_config_path(os.path.join(self._tmpdir, "_vizdoom.ini"))
        game.set_screen_resolution(SCREEN_RESOLUTION)
        game.set_screen_format(vzd.ScreenFormat.GRAY8)
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        game.set_mode(vzd.Mode.PLAYER)
        game.set_labels_buffer_enabled(self.privileged)
        game.set_objects_info_enabled(self.privileged)
        # Should this process die without closing it (a SIGKILL), the engine dies too.
        reaper.watch(self._tmpdir)
        game.init()
        self.game = game
        self._done = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode.

        Args:
            seed: seeds ``self.np_random``; the engine's seed is drawn from it, so
                the same seed gives the same episode, and later unseeded resets
                continue a reproducible sequence.
            options: unused.

        Returns:
            (obs u8[80, 80, 1], info) with ``info["doom_seed"]``, the engine seed.
        """
        super().reset(seed=seed)
        if self.game is None or not self.game.is_running():
            self._start_game()  # closed, or the engine process died
        doom_seed = int(self.np_random.integers(0, 2**32))
        self.game.set_seed(doom_seed)
        self.game.new_episode()
        self._done = False
        self._tics = self._steps = 0
        self._return = 0.0
        self._observe()
        return self._obs, {"doom_seed": doom_seed}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Holds ``action``'s button for ``frame_skip`` tics (fewer if the timeout comes first).

        Returns:
            (obs u8[80, 80, 1], reward summed over the tics, terminated, truncated,
            info). At the episode's end ``info`` has ``episode_return`` and
            ``episode_length`` (agent steps). On a terminating step the engine has
            no new frame, so ``obs`` repeats the previous one.
        """
        if self._done:
            raise RuntimeError("the episode is over (or never started); call reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} not in {self.action_space}")
        timeout = self.task.timeout
        tics = self.frame_skip if timeout <= 0 else min(self.frame_skip, timeout - self._tics)
        reward = float(self.game.make_action(self._actions[int(action)], tics))
        self._tics += tics
        self._steps += 1
        self._return += reward
        finished = self.game.is_episode_finished()
        truncated = (timeout > 0 and self._tics >= timeout and not finished) or (
            finished and self.game.is_episode_timeout_reached()
        )
        terminated = finished and not truncated
        if not finished:
            self._observe()
        info: dict[str, Any] = {}
        if terminated or truncated:
            self._done = True
            info = {"episode_return": self._return, "episode_length": self._steps}
        return self._obs, reward, terminated, truncated, info

    def _observe(self) -> None:
        """Reads the engine's current state into ``self._state`` and ``self._obs``."""
        self._state = self.game.get_state()
        self._obs = downscale(self._state.screen_buffer)

    def render(self) -> np.ndarray | None:
        """The last engine frame as u8[240, 320, 3] (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return np.repeat(self._state.screen_buffer[..., None], 3, axis=2)

    def privileged_state(self) -> dict[str, Any]:
        """The game's hidden state at the last observation, for scripted experts only.

        Coordinates are Doom map units (x east, y north; the player is about 32
        wide). Angles are degrees in [0, 360), counter-clockwise from east (+x),
        so TURN_LEFT increases the player's ``angle``. ``bearing`` is the turn
        from the player's heading to the object, in [−180, 180), positive to the
        left: aim by turning right while it is negative. Screen boxes are
        ``(x, y, width, height)`` of the object's visible pixels, origin at the
        frame's top-left, x to the right and y down; ``box`` is in engine pixels
        (240×320 frame), ``obs_box`` in observation pixels (80×80).

        Velocities are map units per tic and come from the engine's momentum:
        projectiles have it (a rocket flies at 20), but walking monsters move in
        steps and report 0, so to lead a target difference its positions
        between steps (``frame_skip`` tics apart). In predict_position an ATTACK
        in the first step, or held since then, does not fire the launcher;
        press it later (releasing once if it was held).

        Returns:
            A dict:

            - ``tic``: tics played in this episode (after the start delay).
            - ``player``: ``{"x", "y", "z", "angle", "vx", "vy"}`` floats.
            - ``variables``: ``{name: float}`` for ``PRIVILEGED_VARIABLES``
              (``HEALTH``, ``AMMO2`` = pistol bullets, ``KILLCOUNT``, …).
            - ``objects``: list, nearest first, of every thing in the level but the
              player (monsters, items, projectiles, …): ``{"id", "name", "x",
              "y", "z", "angle", "vx", "vy", "vz", "distance" (in the x-y plane),
              "bearing", "visible" (on screen), "box", "obs_box"}``; the boxes
              are None when the object is not visible.

        Raises:
            RuntimeError: unless the environment was made with ``privileged=True``
                and reset.
        """
        if not self.privileged or self._state is None:
            raise RuntimeError("privileged_state() needs DoomEnv(..., privileged=True) and reset()")
        gv = vzd.GameVariable
        get = self.game.get_game_variable
        player = {
            "x": get(gv.POSITION_X), "y": get(gv.POSITION_Y), "z": get(gv.POSITION_Z),
            "angle": get(gv.ANGLE), "vx": get(gv.VELOCITY_X), "vy": get(gv.VELOCITY_Y),
        }
        labels = {label.object_id: label for label in self._state.labels}
        objects = [
            _object_entry(obj, labels.get(obj.id), player)
            for obj in self._state.objects
            if obj.name != _PLAYER_NAME
        ]
        objects.sort(key=lambda o: o["distance"])
        return {
            "tic": self._tics,
            "player": player,
            "variables": {name: get(getattr(gv, name)) for name in PRIVILEGED_VARIABLES},
            "objects": objects,
        }

    def engine_pid(self) -> int | None:
        """The pid of this environment's engine process (None if it is not running)."""
        import psutil

        if self._tmpdir is None:
            return None
        for child in psutil.Process().children(recursive=True):
            try:
                if self._tmpdir in " ".join(child.cmdline()):
                    return child.pid
            except psutil.Error:
                continue
        return None

    def close(self) -> None:
        """Stops the engine and removes its temporary files; safe to call twice."""
        if self.game is not None:
            self.game.close()
            reaper.forget(self._tmpdir)
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
        self._done = True


def make(task: str | Task, profile: str = "paper", **overrides: Any) -> DoomEnv:
    """Makes a ``DoomEnv``; ``overrides`` are ``Task`` fields and ``ENV_OPTIONS``.

    Example: ``make("basic", timeout=20, privileged=True)``.
    """
    return DoomEnv(task, profile, **overrides)


def factory(task: str, profile: str = "paper", timeout: int | None = None):
    """A run's environment factory: ``factory(...)() -> DoomEnv`` (``timeout`` in tics
    overrides the task's; None keeps it). Training, evaluation and self-teaching build
    their environments with it unless the caller passes its own ``env_fn``."""
    overrides = {} if timeout is None else {"timeout": timeout}
    return lambda: make(task, profile, **overrides)


def _camel(name: str) -> str:
    return "".join(part.title() for part in name.split("_"))


# Gymnasium id -> sgrl task name.
ENV_IDS: dict[str, str] = {
    **{f"sgrl/{_camel(name)}-v0": name for name in TASK_NAMES},
    **{f"sgrl/{paper}-v0": name for paper, name in PAPER_NAMES.items()},
}


def _register() -> None:
    """Registers ``ENV_IDS`` with Gymnasium (once per process)."""
    for env_id, name in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="sgrl.envs:DoomEnv", kwargs={"task": name})


_register()
