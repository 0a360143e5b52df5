"""Each process's metrics as TensorBoard scalars (`RunConfig.tensorboard`, `--tensorboard`).

A process writes its own event files under ``<run-dir>/<process>/tb/``, inside its own private
folder (0700: an agent's scalars include its own return; in docker-compose the folder is the
process's own volume), with the documented metric names as tags (docs/metrics.md) and the
iteration as the step, so ``tensorboard --logdir <run-dir>`` shows every process side by
side. A resumed process purges the events from its first iteration on, so a re-done
iteration is drawn once; a fresh start (``--overwrite``) deletes the earlier event files. Needs
the optional ``tensorboard`` extra.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from run_contract.rundir import private_dir

TB_DIR = "tb"
"""each process folder's subfolder of event files."""
EVENTS = "events.out.tfevents.*"
"""the names of TensorBoard's event files."""
MISSING = (
    "--tensorboard needs the tensorboard package: pip install tensorboard (in a clone of "
    "matrpo-bus: pip install -e '.[tensorboard]')"
)


def check_available() -> None:
    """Raise RuntimeError with the install hint when the tensorboard package is missing."""
    if importlib.util.find_spec("tensorboard") is None:
        raise RuntimeError(MISSING)


class ScalarWriter:
    """One process's scalars: ``write(step, metrics)`` adds every finite number of `metrics`.

    Args:
        run_dir: the run directory.
        process: the process's name (``env_server``, ``agent_<q>``, ``central``).
        first_step: the first iteration this process runs (> 0 on resume: later events of an
            earlier attempt are purged; 0: a fresh start, earlier event files are deleted).
    """

    def __init__(self, run_dir: Path, process: str, first_step: int = 0) -> None:
        check_available()
        from torch.utils.tensorboard import SummaryWriter

        self.path = private_dir(Path(run_dir) / process / TB_DIR)
        if first_step == 0:  # the run starts over: an earlier attempt's curves are not its own
            for old in self.path.glob(EVENTS):
                old.unlink(missing_ok=True)
        self._writer = SummaryWriter(str(self.path), purge_step=first_step or None)

    def write(self, step: int, metrics: Mapping[str, Any]) -> None:
        for name, value in metrics.items():
            if name == "iteration" or isinstance(value, bool):
                continue
            if isinstance(value, int | float) and math.isfinite(value):
                self._writer.add_scalar(name, float(value), step)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
