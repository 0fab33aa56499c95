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
    from sgrl.actors import EngineFailure
    from sgrl.checkpoint import CheckpointError
    from sgrl.config import ConfigError
    from sgrl.datasets import DatasetError
    from sgrl.runs import RunError
    from sgrl.train import Stopped

    try:
        body()
    except (ConfigError, RunError, DatasetError) as e:  # bad input: nothing was done
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (CheckpointError, EngineFailure) as e:  # the machine failed; resumable
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Stopped as e:
        print(f"sgrl: {e}", file=sys.stderr)
        return 128 + e.signum
    return 0
