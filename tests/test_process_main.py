"""How a process's main reports what its run raised (bus_schema.process_main)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import BaseModel

from bus_schema import session
from bus_schema.process_main import process_main


class _Cfg(BaseModel):
    name: str


@pytest.fixture
def config(tmp_path: Path) -> Iterator[list[str]]:
    path = tmp_path / "cfg.json"
    path.write_text('{"name": "x"}')
    yield ["--config", str(path)]
    session._STOPPING.clear()


def _broken_lock(_cfg: _Cfg) -> int:
    raise RuntimeError("release unlocked lock")


def test_an_exception_while_stopping_on_sigterm_exits_zero_and_shows_it(
    config: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    session._STOPPING.set()  # what the SIGTERM handler sets before it raises SystemExit
    assert process_main(config, prog="p", description="", config_type=_Cfg, run=_broken_lock) == 0
    err = capsys.readouterr().err
    assert "RuntimeError: release unlocked lock" in err and "while stopping on SIGTERM" in err


def test_an_exception_without_sigterm_is_a_failure(config: list[str]) -> None:
    with pytest.raises(RuntimeError, match="release unlocked lock"):
        process_main(config, prog="p", description="", config_type=_Cfg, run=_broken_lock)
