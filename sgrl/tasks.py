"""The five ViZDoom tasks of the paper, as pure data.

Two profiles:

- ``paper`` (default): the OpenAI Gym Doom (gym-doom, 2017) settings that the
  paper trained on, restored on top of ViZDoom 1.3's scenario files
  (docs/design.md, "Tasks (paper-era settings)").
- ``vizdoom``: exactly the values of ViZDoom 1.3.2's stock ``.cfg`` files
  (``tests/test_envs.py`` checks them against the files), for comparison with
  work that uses ViZDoom's own Gymnasium environments.

A :class:`Task` holds every setting that differs between the two; everything
else (map, rendering of weapon/crosshair/decals, game variables) comes from the
scenario's ``.cfg`` file. ``sgrl.envs`` applies a task; this module imports
neither ``vizdoom`` nor ``gymnasium``.
"""

from __future__ import annotations

import dataclasses

__all__ = ["PAPER_NAMES", "PROFILES", "TASK_NAMES", "Task", "get_task", "task_fields"]


@dataclasses.dataclass(frozen=True)
class Task:
    """One ViZDoom task: the scenario file plus the settings applied over it.

    Attributes:
        name: sgrl's short name (``"basic"``, ``"corridor"``, …).
        scenario: stem of the ``.cfg``/``.wad`` pair in ``vizdoom.scenarios_path``.
        skill: Doom skill as ``DoomGame.set_doom_skill`` takes it, 1 (easiest) … 5.
        timeout: episode length limit in game tics *after* ``start_time`` (ViZDoom
            counts its timeout from the end of the start delay); 0 means none.
            35 tics are one second of game time; with frame-skip 4 the agent gets
            ``ceil(timeout / 4)`` steps at most.
        start_time: tics the engine runs with no input before the agent's first
            observation (``set_episode_start_time``).
        buttons: ViZDoom ``Button`` names; the environment's action ``i > 0``
            presses ``buttons[i - 1]`` and action 0 presses nothing.
        living_reward: reward added on every tic (``set_living_reward``).
        death_penalty: amount *subtracted* once when the player dies
            (``set_death_penalty``; ViZDoom's sign convention, so 100 means −100).
        render_hud: whether the status bar (health, ammo) is drawn into the frame.
        game_args: extra engine arguments; replaces the ``.cfg`` file's
            ``game_args`` (``""`` removes them, e.g. ``+sv_noautoaim 1``).
    """

    name: str
    scenario: str
    skill: int
    timeout: int
    start_time: int
    buttons: tuple[str, ...]
    living_reward: float = 0.0
    death_penalty: float = 0.0
    render_hud: bool = False
    game_args: str = ""

    @property
    def action_names(self) -> tuple[str, ...]:
        """The name of each action index: 0 presses nothing ("NOOP"), i > 0 ``buttons[i - 1]``."""
        return ("NOOP", *self.buttons)


_ATTACK_TURN = ("ATTACK", "TURN_RIGHT", "TURN_LEFT")

# gym-doom's settings (docs/design.md). Button order follows gym-doom's action list,
# so that action indices mean what they meant in the paper.
_PAPER = {
    "basic": Task(
        "basic", "basic", skill=4, timeout=350, start_time=14,
        buttons=("ATTACK", "MOVE_RIGHT", "MOVE_LEFT"), living_reward=-1.0,
    ),
    "corridor": Task(
        "corridor", "deadly_corridor", skill=1, timeout=2100, start_time=1,
        buttons=("ATTACK", "MOVE_RIGHT", "MOVE_LEFT", "MOVE_FORWARD", "TURN_RIGHT", "TURN_LEFT"),
        death_penalty=100.0,
    ),
    "defend_center": Task(
        "defend_center", "defend_the_center", skill=4, timeout=2100, start_time=14,
        buttons=_ATTACK_TURN, death_penalty=1.0,
    ),
    "health": Task(
        "health", "health_gathering", skill=4, timeout=2100, start_time=14,
        buttons=("MOVE_FORWARD", "TURN_RIGHT", "TURN_LEFT"), living_reward=1.0,
        death_penalty=100.0, render_hud=True,
    ),
    "predict_position": Task(
        "predict_position", "predict_position", skill=3, timeout=700, start_time=16,
        buttons=_ATTACK_TURN, living_reward=-0.0001, render_hud=True,
    ),
}

# ViZDoom 1.3.2's stock .cfg values (skill/start time fall back to the engine's
# defaults, 3 and 1, where a file sets none); buttons in the files' order.
_VIZDOOM = {
    "basic": Task(
        "basic", "basic", skill=5, timeout=300, start_time=14,
        buttons=("MOVE_LEFT", "MOVE_RIGHT", "ATTACK"), living_reward=-1.0,
    ),
    "corridor": Task(
        "corridor", "deadly_corridor", skill=5, timeout=2100, start_time=1,
        buttons=("MOVE_LEFT", "MOVE_RIGHT", "ATTACK", "MOVE_FORWARD", "MOVE_BACKWARD",
                 "TURN_LEFT", "TURN_RIGHT"),
        death_penalty=100.0,
    ),
    "defend_center": Task(
        "defend_center", "defend_the_center", skill=3, timeout=2100, start_time=10,
        buttons=("TURN_LEFT", "TURN_RIGHT", "ATTACK"), death_penalty=1.0,
    ),
    "health": Task(
        "health", "health_gathering", skill=3, timeout=2100, start_time=1,
        buttons=("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD"), living_reward=1.0,
        death_penalty=100.0,
    ),
    "predict_position": Task(
        "predict_position", "predict_position", skill=1, timeout=300, start_time=16,
        buttons=("TURN_LEFT", "TURN_RIGHT", "ATTACK"), living_reward=-0.001,
        game_args="+sv_noautoaim 1",
    ),
}

_TABLES = {"paper": _PAPER, "vizdoom": _VIZDOOM}

TASK_NAMES: tuple[str, ...] = tuple(_PAPER)
PROFILES: tuple[str, ...] = tuple(_TABLES)
# The paper's (gym-doom's) names for the same tasks.
PAPER_NAMES: dict[str, str] = {
    "DoomBasic": "basic",
    "DoomCorridor": "corridor",
    "DoomDefendCenter": "defend_center",
    "DoomHealthGathering": "health",
    "DoomPredictPosition": "predict_position",
}


def task_fields() -> tuple[str, ...]:
    """Names of the :class:`Task` fields that can be overridden (all but ``name``)."""
    return tuple(f.name for f in dataclasses.fields(Task) if f.name != "name")


def get_task(name: str, profile: str = "paper") -> Task:
    """Looks up a task.

    Args:
        name: an sgrl name (``TASK_NAMES``) or a paper name (``PAPER_NAMES``).
        profile: ``"paper"`` or ``"vizdoom"`` (``PROFILES``).

    Returns:
        The task's settings under that profile.

    Raises:
        ValueError: for an unknown name or profile; the message lists the valid ones.
    """
    if profile not in _TABLES:
        raise ValueError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
    key = PAPER_NAMES.get(name, name)
    if key not in _PAPER:
        valid = ", ".join((*TASK_NAMES, *PAPER_NAMES))
        raise ValueError(f"unknown task {name!r}; valid tasks: {valid}")
    return _TABLES[profile][key]
