"""The JSON-lines log every process writes: one object per line with time, process, level, event.

Shared so that `lcdm` can tail and audit every process's log the same way.
"""

from __future__ import annotations

import json
import logging
import sys
import time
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


class LogTail:
    """Reads a JSON-lines log as it grows: ``new()`` returns the entries written since the
    last call (a line still being written is left for the next call)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._offset = 0

    def new(self) -> list[dict[str, Any]]:
        try:
            with self.path.open("rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        self._offset += end
        entries = []
        for line in data[:end].splitlines():
            try:
                entries.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return entries


def append_event(path: Path, process: str, event: str, level: str = "info", **fields: Any) -> None:
    """Append one entry in the format of ``setup_logging`` (for a writer that is not a
    ``logging`` user, such as the supervisor)."""
    entry = {"time": round(time.time(), 6), "process": process, "level": level, "event": event}
    entry.update(fields)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with Path(path).open("a", encoding="utf-8") as f:
        f.write(json.dumps(entry, default=str) + "\n")
