"""Audit a recording against the run's access control and the agents' private data (``lcdm
audit``).

Per sender: keys, message types, counts, bytes and rates. It fails on

- a message on a key that no process of the run may publish under, by the run's generated
  access control (``DIR/zenoh/router.json5``, the policy the router enforced). A Zenoh sample
  does not carry its sender's authenticated name, so the sender of a key is the subject whose
  put (or liveliness token) rule covers it;
- a critic (a message with a Critic's fields, on any key) from anything but an agent;
- any private value of an agent found in any payload, as the encoded number itself, not only
  as a field name: the float fields of its load parameters (utility coefficients, allowance,
  load sizes), its meter series (``uc_mw``), and its per-episode reward and cost
  (``DIR/metrics/<process>.csv``). Every payload is searched byte-wise for the IEEE-754
  float64 of each value in both byte orders (msgpack float64 is big-endian, numpy array data
  little-endian), and, where it parses as msgpack, every msgpack float (float64 or float32)
  and every element of every array map (float64 or float32 data) is compared with the values
  (float32 ones with the float32 rounding of the scalar parameters, reward and cost: a float32
  meter reading would be too often matched by chance among millions of critic weights). A
  float32 match counts only where chance does not explain it (``_by_chance``): a value hidden
  as float32 among a critic's dense weights cannot be told from a coincidence, while its
  float64 encoding is still found by the byte search.
"""

from __future__ import annotations

import csv
import json
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh
from pydantic import BaseModel

from bus_schema import SchemaError, decode
from deploy.bus import acl
from deploy.recording.format import Recorded, RecordingReader
from load_agent.config import AgentConfig

_CRITIC_FIELDS = {"round", "params"}
_TRIVIAL = {0.0, 1.0, -1.0}
_INFRASTRUCTURE = {acl.DSO, acl.RECORDER, acl.REPLAY, acl.VIEW}


@dataclass
class PrivateValues:
    """The agents' private numbers, by owner, as the float64 and float32 values to look for."""

    owner64: dict[float, str] = field(default_factory=dict)
    owner32: dict[float, str] = field(default_factory=dict)

    def add(self, owner: str, values: Any, what: str, float32: bool) -> None:
        for v in np.asarray(values, dtype=float).ravel():
            v = float(v)
            if v in _TRIVIAL or not np.isfinite(v):
                continue
            self.owner64.setdefault(v, f"{owner} {what}")
            if float32:
                self.owner32.setdefault(float(np.float32(v)), f"{owner} {what}")

    def sorted_values(self) -> tuple[np.ndarray, np.ndarray]:
        """The float64 values and the float32 ones, each as a sorted array."""
        return np.array(sorted(self.owner64)), np.array(sorted(self.owner32))

    def bits(self) -> dict[int, str]:
        """The 8 bytes of every float64 value, little- and big-endian, read as one '<u8'."""
        out = {}
        for v, owner in self.owner64.items():
            for order in "<>":
                out[int(np.frombuffer(np.array([v], dtype=f"{order}f8").tobytes(), "<u8")[0])] = (
                    owner
                )
        return out


def private_values(run_dir: Path) -> PrivateValues:
    """Every agent process's private numbers, from its private config and metrics."""
    values = PrivateValues()
    for path in sorted((run_dir / "private").glob("*.json")):
        if path.stem == acl.DSO:
            continue
        cfg = AgentConfig.model_validate_json(path.read_text())
        for load in cfg.loads:
            for name, v in load.model_dump().items():
                if isinstance(v, float):
                    values.add(cfg.process, v, name, float32=True)
        values.add(cfg.process, cfg.uc_mw, "meter series uc_mw", float32=False)
        metrics = run_dir / "metrics" / f"{cfg.process}.csv"
        if metrics.exists():
            with metrics.open() as f:
                for row in csv.DictReader(f):
                    for col in ("return", "cost"):
                        if row.get(col):
                            values.add(cfg.process, float(row[col]), f"episode {col}", True)
    return values


class SenderStats(BaseModel):
    keys: list[str]
    types: dict[str, int]
    messages: int
    bytes: int
    messages_per_s: float
    bytes_per_s: float


class AuditReport(BaseModel):
    file: str
    run: str
    duration_s: float
    senders: dict[str, SenderStats]
    violations: list[str]

    @property
    def ok(self) -> bool:
        return not self.violations


def _rights(policy: dict[str, Any]) -> dict[str, list[zenoh.KeyExpr]]:
    return {
        subject: [zenoh.KeyExpr(k) for k in exprs]
        for subject, exprs in acl.put_rights(policy).items()
    }


def _walk(obj: Any) -> Iterator[tuple[str, Any]]:
    """(kind, value) of every float and every array map inside a msgpack document."""
    if isinstance(obj, float):
        yield "float", obj
    elif isinstance(obj, dict):
        if set(obj) == {"dtype", "shape", "data"} and isinstance(obj["data"], bytes):
            yield "array", obj
        else:
            for v in obj.values():
                yield from _walk(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v)


def _member(x: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Which elements of ``x`` are in the sorted array ``table`` (np.isin without re-sorting
    the table on every call)."""
    if not len(table):
        return np.zeros(x.shape, dtype=bool)
    idx = np.minimum(np.searchsorted(table, x), len(table) - 1)
    return table[idx] == x


def _leaks(
    payload: bytes,
    values: PrivateValues,
    bits: dict[int, str],
    patterns: np.ndarray,
    sorted_values: tuple[np.ndarray, np.ndarray],
) -> set[str]:
    """The private values whose encoding appears in ``payload``."""
    found: set[str] = set()
    for offset in range(8):
        n = (len(payload) - offset) // 8
        if n <= 0:
            break
        words = np.frombuffer(payload, dtype="<u8", count=n, offset=offset)
        found.update(bits[int(w)] for w in np.unique(words[_member(words, patterns)]))
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - not msgpack: the byte search above is all there is
        return found
    for kind, v in _walk(doc):
        if kind == "float":
            owner = values.owner64.get(v) or values.owner32.get(v)
            if owner:
                found.add(owner)
        elif v["dtype"] in ("float64", "float32"):
            arr = np.frombuffer(v["data"], dtype="<f8" if v["dtype"] == "float64" else "<f4")
            wide = v["dtype"] == "float64"
            table = values.owner64 if wide else values.owner32
            hits = np.unique(arr[_member(arr.astype(float), sorted_values[0 if wide else 1])])
            found.update(table[float(h)] for h in hits if wide or not _by_chance(arr, float(h)))
    return found


CHANCE_WINDOW = 0.1
"""Relative half-width of the neighbourhood whose density says how often chance alone puts a
float32 element on a given value."""
CHANCE_LIMIT = 1e-6
"""A float32 match is reported only where fewer than this many are expected by chance."""


def _by_chance(arr: np.ndarray, v: float) -> bool:
    """Whether an exact float32 match of ``v`` in ``arr`` is what chance gives: the expected
    number of elements on v's float32 value, from the other elements within
    ``CHANCE_WINDOW`` of v, is at least ``CHANCE_LIMIT``. Among a critic's dense weights an
    exact coincidence with one of ~30 private values happens in about one run in ten (seen:
    agent-17's p_tr_mw in agent-12's critic); a lone value among few neighbours is reported."""
    window = 2.0 * CHANCE_WINDOW * abs(v)
    near = np.abs(arr.astype(float) - v) <= window / 2.0
    others = int(np.count_nonzero(near)) - int(np.count_nonzero(arr == np.float32(v)))
    return others * float(np.spacing(np.float32(v))) / window >= CHANCE_LIMIT


def _type_of(sample: Recorded, doc_fields: set[str]) -> str:
    if sample.kind == "liveliness":
        return "liveliness"
    if sample.kind == "delete":
        return "delete"
    try:
        return type(decode(sample.key, sample.payload)).__name__
    except SchemaError as err:
        critic = " (critic fields)" if doc_fields >= _CRITIC_FIELDS else ""
        return f"rejected: {err.field}{critic}"


def _fields(payload: bytes) -> set[str]:
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - not msgpack
        return set()
    return {str(k) for k in doc} if isinstance(doc, dict) else set()


def audit(path: Path, run_dir: Path) -> AuditReport:
    """Audit the recording ``path`` of the run in ``run_dir``."""
    router = run_dir / "zenoh" / "router.json5"
    if not router.exists():
        raise ValueError(f"--run-dir {run_dir}: no zenoh/router.json5 (not a run directory)")
    policy = json.loads(router.read_text())["access_control"]
    puts = _rights(policy)
    tokens = {
        s: [zenoh.KeyExpr(k) for k in exprs]
        for s, exprs in acl.put_rights(policy, message="liveliness_token").items()
    }
    values = private_values(run_dir)
    bits = values.bits()
    patterns = np.array(sorted(bits), dtype="<u8")
    sorted_values = values.sorted_values()
    reader = RecordingReader(path)
    meta = reader.read_meta()
    stats: dict[str, dict[str, Any]] = {}
    violations: list[str] = []
    first = last = None
    for s in reader:
        first = s.log_time_ns if first is None else first
        last = s.log_time_ns
        rights = tokens if s.kind == "liveliness" else puts
        key = zenoh.KeyExpr(s.key)
        senders = sorted(
            sub for sub, exprs in rights.items() if any(e.includes(key) for e in exprs)
        )
        sender = next((x for x in senders if x != acl.REPLAY), senders[0] if senders else None)
        fields = _fields(s.payload)
        kind = _type_of(s, fields)
        st = stats.setdefault(
            sender or "(no subject)", {"keys": set(), "types": Counter(), "n": 0, "bytes": 0}
        )
        st["keys"].add(s.key)
        st["types"][kind] += 1
        st["n"] += 1
        st["bytes"] += len(s.payload)
        where = f"{s.key} (message {s.sequence} of its channel)"
        if sender is None:
            violations.append(f"{where}: no process of this run may publish under this key")
        is_critic = kind == "Critic" or fields >= _CRITIC_FIELDS
        if is_critic and (sender is None or sender in _INFRASTRUCTURE):
            violations.append(f"{where}: a critic published by {sender or 'no agent'}")
        for owner in sorted(_leaks(s.payload, values, bits, patterns, sorted_values)):
            violations.append(f"{where}: carries a private value of {owner}")
    duration = (last - first) / 1e9 if first is not None and last != first else 0.0
    rate = 1.0 / duration if duration > 0 else 0.0
    senders = {
        name: SenderStats(
            keys=sorted(st["keys"]),
            types=dict(st["types"]),
            messages=st["n"],
            bytes=st["bytes"],
            messages_per_s=st["n"] * rate,
            bytes_per_s=st["bytes"] * rate,
        )
        for name, st in sorted(stats.items())
    }
    return AuditReport(
        file=str(path), run=meta.run, duration_s=duration, senders=senders, violations=violations
    )
