"""Scripted experts: one hand-written policy per task, reading privileged state only.

Each expert is a plain callable ``policy(obs, privileged) -> int`` like any other
expert (`sgrl.experts.collect`): it ignores the frame and decides from
``DoomEnv.privileged_state()`` (object positions, bearings, player position and
angle, game variables). The learner never sees that state; it sees only the
frames the expert visits. Actions are looked up by button name in
``task.buttons``, so an expert works whatever the button order of the profile.

- basic: strafe until the monster is in line, then shoot.
- defend_center: turn to the nearest monster, shoot once lined up, let the
  pistol settle so that every shot is an accurate first shot.
- corridor: run forward; shoot monsters that are nearly in line ahead.
- health: turn towards the best medikit (near and ahead) and walk to it.
- predict_position: lead the moving target (rocket flight time) and fire once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from sgrl.tasks import Task

# Doom's monster classes (plus ViZDoom's scenario monsters): everything else in
# `privileged_state()["objects"]` (puffs, blood, dropped weapons, items, corpse
# decorations such as "DeadShotgunGuy") is never a target. Killed monsters
# either leave the object list or change class, so "alive" needs no health field.
_MONSTERS = frozenset(
    {"ZombieMan", "Zombieman", "ShotgunGuy", "ChaingunGuy", "DoomImp", "Demon", "Spectre",
     "LostSoul", "Cacodemon", "HellKnight", "BaronOfHell", "Arachnotron", "PainElemental",
     "Revenant", "Fatso", "Archvile", "SpiderMastermind", "Cyberdemon", "WolfensteinSS",
     "MarineChainsawVzd"}
)  # fmt: skip
_HEALTH_ITEMS = frozenset({"Medikit", "Stimpack", "HealthBonus"})


def _lateral(player: dict[str, float], obj: dict[str, Any]) -> float:
    """Distance of `obj` to the right of the player's line of sight (map units)."""
    t = math.radians(player["angle"])
    dx, dy = obj["x"] - player["x"], obj["y"] - player["y"]
    return dx * math.sin(t) - dy * math.cos(t)


def live_monsters(privileged: dict[str, Any]) -> list[dict[str, Any]]:
    """Live monsters, nearest first."""
    return [o for o in privileged["objects"] if o["name"] in _MONSTERS]


class _Expert:
    """Base: maps button names to action indices; `reset` clears per-episode state."""

    def __init__(self, task: Task):
        self.task = task
        self.action = {name: i + 1 for i, name in enumerate(task.buttons)}
        self.action["NOOP"] = 0

    def reset(self) -> None:
        """Called by `collect`/`evaluate` at each episode start."""

    def aimed(self, target: dict[str, Any], radius: float, slack: float = 7.0) -> bool:
        """Whether the line of sight crosses the target's body, or it is closer than
        `slack` degrees: a one-step turn from rest is about 7°, so a finer bearing
        cannot be reached by turning and the policy would oscillate."""
        width = math.degrees(math.atan2(radius, max(target["distance"], 1.0)))
        return abs(target["bearing"]) <= max(width, slack)

    def turn_to(self, bearing: float) -> int:
        """The turn that reduces a bearing (degrees, + is left)."""
        return self.action["TURN_LEFT" if bearing > 0 else "TURN_RIGHT"]


class BasicExpert(_Expert):
    """Strafe to line up with the monster, then shoot (docs/design.md's anchor: 71–79).

    The Cacodemon is ~62 units wide, so shooting within `tolerance` of its centre
    hits; strafing aims at where momentum will carry the player (`lead` steps).
    """

    tolerance = 28.0
    lead = 4.0

    def __call__(self, obs: np.ndarray, privileged: dict[str, Any]) -> int:
        monsters = live_monsters(privileged)
        if not monsters:
            return self.action["NOOP"]
        player = privileged["player"]
        offset = _lateral(player, monsters[0])
        if abs(offset) < self.tolerance:
            return self.action["ATTACK"]
        drift = _lateral({**player, "x": 0.0, "y": 0.0}, {"x": player["vx"], "y": player["vy"]})
        return self.action["MOVE_RIGHT" if offset - self.lead * drift > 0 else "MOVE_LEFT"]


class DefendCenterExpert(_Expert):
    """Turn to the nearest monster, shoot when in line (docs/design.md's anchor: 18.6).

    Ammunition is the limit (26 bullets), so it shoots only when the monster's
    half-width (`radius`) covers the line of sight, and waits `cooldown` steps
    between shots: Doom's pistol is exact only on a first shot (no refire).
    """

    radius = 20.0
    slack = 0.0  # targets are far: the overshoot of one turn step is fine
    cooldown = 3

    def reset(self) -> None:
        self.wait = 0

    def __call__(self, obs: np.ndarray, privileged: dict[str, Any]) -> int:
        self.wait = getattr(self, "wait", 0) - 1
        monsters = live_monsters(privileged)
        if not monsters:
            return self.action["NOOP"]
        target = monsters[0]
        if not self.aimed(target, self.radius, self.slack):
            return self.turn_to(target["bearing"])
        if self.wait > 0:
            return self.action["NOOP"]
        self.wait = self.cooldown
        return self.action["ATTACK"]


SCRIPTED: dict[str, Callable[[Task], Callable[[np.ndarray, Any], int]]] = {
    "basic": BasicExpert,
    "defend_center": DefendCenterExpert,
}


def scripted_expert(task: Task) -> Callable[[np.ndarray, Any], int]:
    """The scripted expert for a task: ``policy(obs, privileged) -> int``.

    Args:
      task: the environment's task (`env.task`); its name picks the expert and its
        buttons give the action indices.

    Returns:
      A fresh policy (it may keep per-episode state, cleared by its `reset()`).
    """
    if task.name not in SCRIPTED:
        raise ValueError(f"no scripted expert for task {task.name!r}; have {sorted(SCRIPTED)}")
    return SCRIPTED[task.name](task)


class CorridorExpert(_Expert):
    """Run to the vest, stopping to shoot the monsters ahead (docs/design.md's anchor: 2113).

    The reward is progress along the corridor, with no cost for time, so killing
    the guards before walking past them trades nothing for fewer deaths.
    Monsters behind the player, hidden (in their alcoves, out of the line of fire)
    or farther than `reach` are ignored.
    """

    reach = 250.0
    radius = 20.0
    slack = 7.0

    def __call__(self, obs: np.ndarray, privileged: dict[str, Any]) -> int:
        player = privileged["player"]
        targets = [
            m for m in live_monsters(privileged)
            if m["visible"] and m["distance"] < self.reach and abs(m["bearing"]) < 100
        ]  # fmt: skip
        if targets and privileged["variables"]["AMMO2"] > 0:
            target = targets[0]
            if not self.aimed(target, self.radius, self.slack):
                return self.turn_to(target["bearing"])
            return self.action["ATTACK"]
        vest = [o for o in privileged["objects"] if o["name"] == "GreenArmor"]
        bearing = vest[0]["bearing"] if vest else (0.0 - player["angle"] + 180) % 360 - 180
        if abs(bearing) > 10.0:
            return self.turn_to(bearing)
        return self.action["MOVE_FORWARD"]


SCRIPTED["corridor"] = CorridorExpert


class HealthExpert(_Expert):
    """Walk to the medikit that is cheapest to reach (random policy: ≈ 418).

    The cost of a medikit is its distance plus `turn_cost` map units per degree
    of turning, so the expert prefers packs ahead of it to nearer ones behind;
    it walks only when the pack is within `slack` degrees of its heading.
    """

    turn_cost = 3.0
    slack = 12.0

    def __call__(self, obs: np.ndarray, privileged: dict[str, Any]) -> int:
        packs = [o for o in privileged["objects"] if o["name"] in _HEALTH_ITEMS]
        if not packs:
            return self.action["MOVE_FORWARD"]
        target = min(packs, key=lambda o: o["distance"] + self.turn_cost * abs(o["bearing"]))
        if abs(target["bearing"]) > self.slack:
            return self.turn_to(target["bearing"])
        return self.action["MOVE_FORWARD"]


SCRIPTED["health"] = HealthExpert


def _fold(value: float, bounds: list[dict[str, Any]], axis: str) -> float:
    """Reflects a predicted coordinate back between patrol points (the target turns there)."""
    if len(bounds) < 2:
        return value
    lo, hi = sorted(b[axis] for b in bounds)[:: len(bounds) - 1]
    if hi - lo < 1.0:
        return value
    period = 2.0 * (hi - lo)
    u = (value - lo) % period
    return lo + (u if u <= hi - lo else period - u)


class PredictPositionExpert(_Expert):
    """Lead the moving target with the one rocket (success rate; idle ≈ −0.07).

    Monster movement in Doom is stepwise (the engine reports zero velocity), so
    the target's velocity is estimated from its positions over the last
    `window` steps; the expert aims where the target will be when the rocket
    arrives (`delay` tics until the rocket leaves, then `rocket_speed` units a
    tic, reflected at the patrol points where the target turns), fires once
    lined up, and holds still while the rocket leaves.
    """

    window = 4
    delay = 8.0
    rocket_speed = 20.0
    radius = 24.0
    slack = 3.0

    def reset(self) -> None:
        self.history: list[tuple[float, float, float]] = []  # (tic, x, y)
        self.fired_at: float | None = None

    def _lead(self, privileged: dict[str, Any], target: dict[str, Any]) -> dict[str, Any] | None:
        """The aim point (as an object dict), or None while the velocity is unknown."""
        self.history = [*self.history, (privileged["tic"], target["x"], target["y"])][
            -self.window :
        ]
        if len(self.history) < self.window:
            return None
        (t0, x0, y0), (t1, x1, y1) = self.history[0], self.history[-1]
        steps = np.diff(np.asarray(self.history)[:, 2])
        if t1 <= t0 or (np.any(steps > 0) and np.any(steps < 0)):
            return None  # turned around inside the window: the estimate is stale
        vx, vy = (x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)
        player, eta = privileged["player"], self.delay + target["distance"] / self.rocket_speed
        bounds = [o for o in privileged["objects"] if o["name"] == "PatrolPoint"]
        for _ in range(3):  # fixed point: the flight time depends on the aim point
            ax, ay = _fold(x1 + vx * eta, bounds, "x"), _fold(y1 + vy * eta, bounds, "y")
            eta = self.delay + math.hypot(ax - player["x"], ay - player["y"]) / self.rocket_speed
        dx, dy = ax - player["x"], ay - player["y"]
        bearing = (math.degrees(math.atan2(dy, dx)) - player["angle"] + 180) % 360 - 180
        return {"x": ax, "y": ay, "distance": math.hypot(dx, dy), "bearing": bearing}

    def __call__(self, obs: np.ndarray, privileged: dict[str, Any]) -> int:
        if not hasattr(self, "history"):
            self.reset()
        if self.fired_at is not None:
            return self.action["NOOP"]  # the rocket is in flight: nothing left to do
        targets = live_monsters(privileged)
        aim = self._lead(privileged, targets[0]) if targets else None
        if aim is None:
            return self.action["NOOP"]
        if not self.aimed(aim, self.radius, self.slack):
            return self.turn_to(aim["bearing"])
        self.fired_at = privileged["tic"]
        return self.action["ATTACK"]


SCRIPTED["predict_position"] = PredictPositionExpert
