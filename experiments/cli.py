"""How every experiment command ends: the exit status and one line for each kind of failure.

    return cli.exit_status(lambda: train(cfg))

* bad input (ConfigError, RunError, DatasetError): ``error: …``, status 2; nothing was done;
* the machine failed (CheckpointError, EngineFailure): ``error: …``, status 1; resumable;
* SIGINT / SIGTERM after a checkpoint (Stopped): ``sgrl: …``, status 128 + the signal.
"""

from __future__ import annotations

import sys
from collections.abc import Callable


def exit_status(body: Callable[[], object]) -> int:
    """Runs ``body`` and maps its outcome to the command's exit status (0 when it returns)."""
    from sgrl.config import ConfigError

    try:
        body()
    except ConfigError as e:  # bad input: nothing was done
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        named = _named_failure(e)
        if named is None:
            raise
        prefix, status = named
        print(f"{prefix}: {e}", file=sys.stderr)
        return status
    return 0


def _named_failure(e: Exception) -> tuple[str, int] | None:
    """The prefix and status of a failure this module names; None for any other.

    Its classes are imported only once a body has failed: their modules import JAX, and
    a body that needs none (a config check, a refusal) then starts in a fraction of a
    second.
    """
    from sgrl.actors import EngineFailure
    from sgrl.checkpoint import CheckpointError
    from sgrl.datasets import DatasetError
    from sgrl.runs import RunError
    from sgrl.train import Stopped

    if isinstance(e, (RunError, DatasetError)):  # bad input: nothing was done
        return "error", 2
    if isinstance(e, (CheckpointError, EngineFailure)):  # the machine failed; resumable
        return "error", 1
    if isinstance(e, Stopped):
        return "sgrl", 128 + e.signum
    return None
