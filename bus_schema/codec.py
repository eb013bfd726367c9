"""msgpack codec of the bus contract: :func:`encode` a model, :func:`decode` a (key, payload).

:func:`decode` is the one way into a process: it returns a valid model or raises
:class:`SchemaError` naming the key, the field and the reason. Checks, in order: payload size
(before unpacking), msgpack well-formedness, the schema version, the model (fields, ranges,
finiteness, shapes), the run id of the key against the message's, and optionally E.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import msgpack
from pydantic import ValidationError

from bus_schema.keys import KeyKind, parse_key
from bus_schema.messages import (
    SCHEMA_VERSION,
    Bid,
    BusResults,
    Critic,
    EpisodeStart,
    FieldError,
    Message,
    Ready,
    Signal,
)

MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
"""Largest payload accepted (32 MiB, checked before unpacking): room for a Critic with
MAX_CRITIC_PARAMS float32 parameters (20 MB) and any realistic Signal."""

_KIND_TYPES: dict[KeyKind, type[Message]] = {
    "episode": EpisodeStart,
    "signal": Signal,
    "buses": BusResults,
    "bid": Bid,
    "ready": Ready,
    "critic": Critic,
}


class SchemaError(ValueError):
    """A message was rejected: ``key`` it arrived on, ``field`` at fault, ``reason``."""

    def __init__(self, key: str | None, field: str, reason: str) -> None:
        super().__init__(f"{key if key is not None else '(encode)'}: field {field}: {reason}")
        self.key = key
        self.field = field
        self.reason = reason


def message_type(key: str) -> type[Message]:
    """The message type a key carries; SchemaError for a key outside the contract."""
    return _match(key)[1]


def _match(key: str) -> tuple[str, type[Message]]:
    parsed = parse_key(key)
    if parsed is not None and parsed.kind in _KIND_TYPES:
        return parsed.run, _KIND_TYPES[parsed.kind]
    raise SchemaError(key, "key", "not a message key of the lcdm contract")


def encode(msg: Message) -> bytes:
    """msgpack bytes of a model (wire names, arrays as dtype/shape/data maps)."""
    payload = msgpack.packb(msg.model_dump(by_alias=True), use_bin_type=True)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise SchemaError(
            None, "payload", f"{len(payload)} bytes exceed MAX_PAYLOAD_BYTES={MAX_PAYLOAD_BYTES}"
        )
    return payload


def _from_validation_error(key: str, err: ValidationError) -> SchemaError:
    """The first error of a ValidationError as a SchemaError with a dotted field path."""
    errors = err.errors(include_url=False)
    first = errors[0]
    path = [str(p) for p in first["loc"]]
    reason = first["msg"]
    cause = first.get("ctx", {}).get("error")
    if isinstance(cause, FieldError):
        path.append(cause.field)
        reason = cause.reason
    elif reason.startswith("Value error, "):
        reason = reason[len("Value error, ") :]
    if len(errors) > 1:
        reason += f" (and {len(errors) - 1} more errors)"
    return SchemaError(key, ".".join(path) or "message", reason)


def decode(
    key: str,
    payload: bytes,
    *,
    n_envs: int | None = None,
    groups: Mapping[int, int] | None = None,
) -> Message:
    """Validate ``payload`` received on ``key`` and return its model.

    ``n_envs``, when given, is the E every array with a day dimension must have
    (EpisodeStart.days, Signal, Bid, BusResults). ``groups``, when given, maps the start of
    every group of days to its size: a Signal, Bid or BusResults must begin at one of them and
    have its size in place of E. Raises SchemaError and nothing else.
    """
    run, cls = _match(key)
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise SchemaError(key, "payload", f"must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise SchemaError(
            key, "payload", f"{len(payload)} bytes exceed MAX_PAYLOAD_BYTES={MAX_PAYLOAD_BYTES}"
        )
    try:
        obj: Any = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - any parser failure means malformed input
        why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise SchemaError(key, "payload", f"not valid msgpack or truncated ({why})") from None
    if not isinstance(obj, dict):
        raise SchemaError(key, "payload", f"must be a msgpack map, got {type(obj).__name__}")
    if "schema" not in obj:
        raise SchemaError(key, "schema", "missing")
    version = obj["schema"]
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise SchemaError(key, "schema", f"unknown schema version {version!r}")
    try:
        msg = cls.model_validate(obj, strict=True)
    except ValidationError as err:
        raise _from_validation_error(key, err) from None
    if msg.run != run:
        raise SchemaError(key, "run", f"message run {msg.run!r} differs from key run {run!r}")
    msg_n_envs = msg.n_envs if isinstance(msg, (EpisodeStart, Signal, Bid, BusResults)) else None
    if groups is not None and isinstance(msg, (Signal, Bid, BusResults)):
        if msg.start not in groups:
            raise SchemaError(key, "start", f"{msg.start} is not the start of a group {groups}")
        if msg_n_envs != groups[msg.start]:
            raise SchemaError(
                key, msg.envs_field, f"{msg_n_envs} days but its group has {groups[msg.start]}"
            )
    elif n_envs is not None and msg_n_envs is not None and msg_n_envs != n_envs:
        raise SchemaError(key, msg.envs_field, f"E = {msg_n_envs} but this run has E = {n_envs}")
    return msg
