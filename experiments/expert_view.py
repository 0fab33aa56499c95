"""How often the scripted expert acts on what its frame does not show.

The scripted experts decide from privileged state (``sgrl.scripted``); the learner sees
only the frames. Where the expert turns or strafes towards a monster that is not on the
screen, its action is not a function of the frame, and no imitation of the frame can
recover it. The probe plays E episodes of the scripted expert (no ε) and counts, over its
steps:

- ``target_off_screen``: the fraction of its sideways steps (turns or strafes) whose
  target, the nearest live monster, is not on the screen;
- ``no_monster_on_screen``: the fraction of all steps with no live monster on the screen,
  and the expert's action frequencies on those steps;
- ``other_monster_on_screen``: the fraction of steps with a monster on the screen that is
  not the target (the frame shows one monster; the expert answers another).

    python -m experiments.expert_view --task defend_center --episodes 6

Deterministic: the episodes' seeds are ``seed``, ``seed + 1``, ... It plays the engine and
prints one JSON object; it writes nothing.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import tyro

from sgrl import envs
from sgrl.scripted import SCRIPTED, live_monsters
from sgrl.tasks import get_task

SIDEWAYS = ("TURN_RIGHT", "TURN_LEFT", "MOVE_RIGHT", "MOVE_LEFT")
TASKS = ("basic", "corridor", "defend_center", "predict_position")
"""The tasks whose scripted expert aims at monsters (health's walks to medikits)."""


@dataclasses.dataclass
class Args:
    task: str = "defend_center"
    """One of ``TASKS``."""
    episodes: int = 6
    """Expert episodes to play."""
    seed: int = 1000
    """The first episode's seed."""


def _on_screen(obj: dict) -> bool:
    return bool(obj["visible"] and obj["obs_box"] is not None)


def probe(args: Args) -> dict:
    if args.task not in TASKS:
        raise SystemExit(f"expert_view: the scripted expert of {args.task!r} aims at no "
                         f"monster; pass --task one of {', '.join(TASKS)}")
    if args.episodes < 1:
        raise SystemExit("expert_view: --episodes must be >= 1")
    task = get_task(args.task)
    names = list(task.action_names)
    sideways = [names.index(b) for b in SIDEWAYS if b in names]
    env = envs.make(args.task, "paper", privileged=True)
    policy = SCRIPTED[args.task](task)
    rows = []  # (action, target on screen, any monster on screen)
    try:
        for ep in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + ep)
            policy.reset()
            done = False
            while not done:
                privileged = env.unwrapped.privileged_state()
                action = policy(obs, privileged)
                monsters = live_monsters(privileged)
                rows.append((action, bool(monsters) and _on_screen(monsters[0]),
                             any(_on_screen(m) for m in monsters)))
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
    finally:
        env.close()
    a = np.array([r[0] for r in rows])
    target, anyone = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    side = np.isin(a, sideways)
    empty = ~anyone
    return {
        "task": args.task, "episodes": args.episodes, "steps": len(rows),
        "actions": dict(zip(names, (np.bincount(a, minlength=len(names)) / len(a))
                            .round(4).tolist(), strict=True)),
        "sideways_steps": int(side.sum()),
        "target_off_screen": round(float((side & ~target).sum() / max(side.sum(), 1)), 4),
        "no_monster_on_screen": round(float(empty.mean()), 4),
        "actions_with_no_monster_on_screen": dict(zip(names, (
            np.bincount(a[empty], minlength=len(names)) / max(empty.sum(), 1))
            .round(4).tolist(), strict=True)),
        "other_monster_on_screen": round(float((anyone & ~target).mean()), 4),
    }


def main() -> None:
    print(json.dumps(probe(tyro.cli(Args)), indent=1))


if __name__ == "__main__":
    main()
