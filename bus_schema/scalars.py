"""TensorBoard scalars of one process: event files beside its JSON-lines log and CSV metrics.

With ``--tensorboard DIR`` every process (and ``lcdm simulate``) writes into DIR/<process>/
one value per tag and training episode (the step). A write that fails is logged as a warning,
never raised: a process must not stop training for its charts. A resumed process adds a new
event file to the same directory; TensorBoard reads them as one run.
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

from bus_schema.jsonlog import log_event

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

MISSING = "--tensorboard needs the tensorboard package: pip install 'lcdm[tensorboard]'"


def require_tensorboard() -> None:
    """Raise ImportError naming ``--tensorboard`` if the tensorboard package is missing."""
    if importlib.util.find_spec("tensorboard") is None:
        raise ImportError(MISSING)


class Scalars:
    """The event files of one process under ``log_dir`` (None: write nothing); opened at the
    first write, flushed after every step, closed on exit (SIGTERM included)."""

    def __init__(self, log_dir: Path | None, logger: logging.Logger) -> None:
        if log_dir is not None:
            require_tensorboard()
        self.log_dir = log_dir
        self.logger = logger
        self._writer: SummaryWriter | None = None

    def write(self, step: int, values: Mapping[str, float]) -> None:
        """One value per tag at ``step`` (NaN, a value not computed, as it is)."""
        if self.log_dir is None:
            return
        try:
            if self._writer is None:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(self.log_dir))
            for tag, value in values.items():
                self._writer.add_scalar(tag, value, step)
            self._writer.flush()
        except Exception as err:  # a chart is not worth a process
            log_event(
                self.logger,
                "tensorboard write failed",
                logging.WARNING,
                step=step,
                log_dir=str(self.log_dir),
                error=repr(err),
            )

    def close(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.close()
        except Exception as err:
            log_event(self.logger, "tensorboard close failed", logging.WARNING, error=repr(err))
        self._writer = None

    def __enter__(self) -> Scalars:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
