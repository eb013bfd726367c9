"""Pydantic validation errors as ``"<field>: <why>"`` lines: the one format of every error about a
config file, a run file or a learner's settings (the field named, then the reason)."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError


def field_errors(err: ValidationError, what: str) -> list[str]:
    """Each error of ``err`` as ``"<field>: <why>"``, ``what`` naming the model (an unknown
    field is "not a <what> field")."""

    def line(e: Any) -> str:
        field = ".".join(str(p) for p in e["loc"]) or "(the file)"
        why = f"not a {what} field" if e["type"] == "extra_forbidden" else e["msg"]
        return f"{field}: {why.removeprefix('Value error, ')}"

    return [line(e) for e in err.errors()]
