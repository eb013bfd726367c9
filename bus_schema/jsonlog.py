"""The JSON-lines log every process writes: one object per line with time, process, level, event.

Shared so that `lcdm` can tail and audit every process's log the same way.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any


class _JsonFormatter(logging.Formatter):
    def __init__(self, process: str) -> None:
        super().__init__()
        self.process = process

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "time": round(record.created, 6),
            "process": self.process,
            "level": record.levelname.lower(),
            "event": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if fields:
            entry.update(fields)
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def setup_logging(process: str, log_file: Path | None, level: int = logging.INFO) -> logging.Logger:
    """Log JSON lines to ``log_file`` (appending, so restarts keep history) and to stderr."""
    logger = logging.getLogger("lcdm")
    logger.handlers.clear()
    logger.setLevel(level)
    logger.propagate = False
    formatter = _JsonFormatter(process)
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_file is not None:
        Path(log_file).parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_file, mode="a", encoding="utf-8"))
    for h in handlers:
        h.setFormatter(formatter)
        logger.addHandler(h)
    return logger


def log_event(logger: logging.Logger, event: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log ``event`` with structured ``fields`` merged into its JSON line."""
    logger.log(level, event, extra={"fields": fields})


def read_log(path: Path) -> list[dict[str, Any]]:
    """All entries of a JSON-lines log (a torn last line from a crash is skipped)."""
    entries = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return entries
