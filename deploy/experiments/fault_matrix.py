"""``lcdm faults matrix``: what each message fault costs a short training, measured.

A cell is one message fault kind at one rate on one key family (``FAMILIES``), received by
every process that receives that family: a one-fault plan (seed = the run seed) and a short
``lcdm up`` with it (cmacpo, ``--no-eval``) in ``OUT/<kind>-<family>-<rate %>``, through
``deploy.run.batch``; ``OUT/clean`` is the same training without a plan. A cell whose plan
``check_plan`` refuses (``corrupt`` on liveliness: a liveliness change has no bytes) is skipped
with the check's reason. A cell past ``timeout_s`` is stopped and recorded as such; a cell
with its ``wall.json`` (one it ended on its own, not interrupted by its batch) and the same
``cell.json`` (the arguments it ran with) is kept on a re-run, any other is run again from
scratch.

Every number comes from the run's own evidence (``deploy.faults.evidence.fault_effects``:
the DSO's ``episode done`` / ``episode void`` events, ``faults.json``; the agents' metrics CSVs
through ``deploy.run.metrics.read_metrics``). ``OUT/matrix.md``, ``OUT/matrix.csv`` and
``OUT/matrix.json`` hold the table.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import statistics
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field

from bus_schema.files import atomic_write_text
from deploy.faults.evidence import fault_effects
from deploy.faults.plan import MESSAGE_KINDS, check_for, parse_plan
from deploy.run.batch import Batch, Wall, earlier_wall, fmt_s
from deploy.run.metrics import read_metrics
from deploy.scenario.model import load_scenario

ALGO = "cmacpo"
CLEAN = "clean"
FAMILIES: dict[str, list[str]] = {
    "bids": ["agent/*/bid"],
    "signals": ["dso/signal"],
    "critics": ["agent/*/critic"],
    "episode": ["dso/episode", "agent/*/ready"],
    "liveliness": ["alive/**"],
}
"""Key families (relative to lcdm/<run>/) and the keys of each."""
UNCHANGED_KINDS = ("duplicate", "reorder")
"""Kinds after which the learning should equal the fault-free run's: compared."""


class Options(BaseModel):
    """What every cell's training is: the same for the clean run and each fault."""

    model_config = ConfigDict(extra="forbid")

    scenario: str
    episodes: int = Field(ge=1)
    envs: int = Field(ge=1)
    seed: int = Field(ge=0)
    delay_ms: float = Field(gt=0.0, description="the delay of a delay cell")
    timeout_s: float = Field(gt=0.0, description="a cell is stopped past this")


class CellRun(BaseModel):
    """``OUT/<cell>/cell.json``: the ``lcdm up`` arguments and plan a cell ran with."""

    args: list[str]
    plan: str | None


class Cell(BaseModel):
    """One row of the table."""

    cell: str
    kind: str | None = None
    family: str | None = None
    rate: float | None = None
    status: Literal["ok", "failed", "timeout", "skipped"]
    reason: str = Field("", description="why a cell was skipped")
    exit_code: int | None = None
    wall_s: float | None = Field(None, description="the whole lcdm up, start-up included")
    injected: int = 0
    episodes_counted: int = 0
    median_episode_s: float | None = None
    ratio: float | None = Field(None, description="median episode wall time / the clean run's")
    imputed_hours: int = Field(0, description="imputed agent-hours of the counted episodes")
    void: int = 0
    imputed_hours_void: int = Field(0, description="imputed agent-hours of the void episodes")
    restarts: int = 0
    rows: dict[str, int] = Field(default_factory=dict, description="metrics rows per agent")
    trained_through: bool | None = Field(
        None, description="every agent has a metrics row for every counted episode (if any)"
    )
    metrics_equal: bool | None = Field(None, description="duplicate, reorder: = clean run's")
    metrics_max_rel_diff: float | None = None


class Spot(NamedTuple):
    """Where a cell sits in the matrix, and its plan (None: the clean run)."""

    cell: str
    kind: str | None = None
    family: str | None = None
    rate: float | None = None
    plan: str | None = None


def spot(kind: str, family: str, rate: float, opts: Options) -> Spot:
    """The cell of ``kind`` at ``rate`` on ``family``, with its one-fault plan as TOML."""
    lines = [
        f"seed = {opts.seed}",
        "[[fault]]",
        f'kind = "{kind}"',
        f"keys = {json.dumps(FAMILIES[family])}",
        f"probability = {rate!r}",
    ]
    if kind == "delay":
        lines.append(f"delay_ms = {opts.delay_ms!r}")
    name = f"{kind}-{family}-{round(100 * rate):d}"
    return Spot(name, kind, family, rate, "\n".join(lines) + "\n")


def skip_reason(where: Spot, opts: Options) -> str | None:
    """Why ``check_plan`` refuses a cell's plan (None: it runs)."""
    assert where.plan is not None
    try:
        check_for(parse_plan(where.plan, "plan.toml"), opts.scenario, ALGO, "plan.toml")
    except ValueError as err:
        return str(err)
    return None


def _metrics_diff(ours: Path, clean: Path) -> float | None:
    """Largest relative difference of the metrics (every numeric column of every row) from
    the clean run's; None when the rows differ (another number per agent)."""
    a, b = read_metrics(ours), read_metrics(clean)
    if a.keys() != b.keys() or any(len(a[k]) != len(b[k]) for k in a):
        return None
    worst = 0.0
    for agent in a:
        for ra, rb in zip(a[agent], b[agent], strict=True):
            for col, va in ra.items():
                if va == rb[col]:
                    continue
                try:
                    x, y = float(va), float(rb[col])
                except ValueError:
                    return None  # a text column (cpo_case) differs
                if not (math.isnan(x) and math.isnan(y)):
                    worst = max(worst, abs(x - y) / max(abs(x), abs(y), 1e-12))
    return worst


def measure(where: Spot, run_dir: Path, agent_ids: Sequence[str], clean: Path | None) -> Cell:
    """A cell's row from what its run left in ``run_dir`` (``clean``: the baseline's run
    directory, for the ratio and the comparison of the metrics)."""
    wall = Wall.model_validate_json((run_dir / "wall.json").read_text())
    fx = fault_effects(run_dir)
    status = "timeout" if wall.timed_out else "ok" if wall.rc == 0 else "failed"
    median = statistics.median(fx.counted.values()) if fx.counted else None
    base = None
    if clean is not None and (clean_fx := fault_effects(clean)).counted:
        base = statistics.median(clean_fx.counted.values())
    metrics = read_metrics(run_dir / "metrics")
    learned = {a: {int(r["episode"]) for r in metrics.get(a, [])} for a in agent_ids}
    diff = None
    if where.kind in UNCHANGED_KINDS and clean is not None:
        diff = _metrics_diff(run_dir / "metrics", clean / "metrics")
    return Cell(
        cell=where.cell,
        kind=where.kind,
        family=where.family,
        rate=where.rate,
        status=status,
        exit_code=wall.rc,
        wall_s=round(wall.wall_s, 1),
        injected=sum(fx.injected.values()),
        episodes_counted=len(fx.counted),
        median_episode_s=median,
        ratio=None if median is None or not base else round(median / base, 3),
        imputed_hours=fx.imputed_hours,
        void=fx.void,
        imputed_hours_void=fx.imputed_hours_void,
        restarts=sum(fx.restarts.values()),
        rows={a: len(metrics.get(a, [])) for a in agent_ids},
        trained_through=all(set(fx.counted) <= learned[a] for a in agent_ids)
        if fx.counted
        else None,
        metrics_equal=None if where.kind not in UNCHANGED_KINDS else diff == 0.0,
        metrics_max_rel_diff=diff,
    )


def run_matrix(
    opts: Options,
    kinds: Sequence[str],
    families: Sequence[str],
    rates: Sequence[float],
    out: Path,
    jobs: int = 1,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True),
) -> list[Cell]:
    """Run the clean baseline and every cell not kept from an earlier run, ``jobs`` at a
    time, logging each cell's outcome with an estimate of what is left; then the rows."""
    if unknown := sorted(set(kinds) - set(MESSAGE_KINDS)):
        raise ValueError(
            f"--kinds: {unknown[0]!r} is not a message fault kind ({', '.join(MESSAGE_KINDS)})"
        )
    if unknown := sorted(set(families) - set(FAMILIES)):
        raise ValueError(f"--families: {unknown[0]!r} is not a key family ({', '.join(FAMILIES)})")
    if bad := [r for r in rates if not 0 < r <= 1]:
        raise ValueError(f"--rates: {bad[0]} is not in (0, 1]")
    agent_ids = load_scenario(opts.scenario).agent_ids  # fails early, naming the field
    out.mkdir(parents=True, exist_ok=True)
    base_args = [
        "--scenario", opts.scenario, "--algo", ALGO, "--episodes", str(opts.episodes),
        "--envs", str(opts.envs), "--seed", str(opts.seed), "--no-eval",
    ]  # fmt: skip
    grid = [Spot(CLEAN), *(spot(k, f, r, opts) for k in kinds for f in families for r in rates)]
    skipped: dict[str, str] = {}
    todo: list[tuple[str, Spot, CellRun]] = []
    for i, where in enumerate(grid, 1):
        head = f"[{i}/{len(grid)} {where.cell}]"
        if where.plan is not None and (why := skip_reason(where, opts)) is not None:
            skipped[where.cell] = why
            log(f"{head} skipped: {why}")
            continue
        run_dir = out / where.cell
        faults = [] if where.plan is None else ["--faults", str(run_dir / "plan.toml")]
        run = CellRun(args=[*base_args, *faults], plan=where.plan)
        record = run_dir / "cell.json"
        if (
            (wall := earlier_wall(run_dir)) is not None
            and not wall.interrupted
            and record.exists()
            and CellRun.model_validate_json(record.read_text()) == run
        ):
            log(f"{head} finished earlier, kept")
            continue
        todo.append((head, where, run))
    batch = Batch(jobs, len(todo) * opts.episodes, log)

    def run_one(head: str, where: Spot, run: CellRun) -> None:
        run_dir = out / where.cell
        if run_dir.exists():  # interrupted or run with other options: measured from scratch
            shutil.rmtree(run_dir)
        run_dir.mkdir()
        if run.plan is not None:
            atomic_write_text(run_dir / "plan.toml", run.plan)
        atomic_write_text(run_dir / "cell.json", run.model_dump_json(indent=1))
        wall = batch.up(run.args, run_dir, head, where.cell, opts.timeout_s)
        cell = measure(where, run_dir, agent_ids, None)
        median = "-" if cell.median_episode_s is None else f"{cell.median_episode_s:.1f} s"
        how = "timed out" if wall.timed_out else f"exit {wall.rc}"
        batch.report(
            head,
            f"{how} in {fmt_s(wall.wall_s)}: {cell.episodes_counted} episodes counted "
            f"(median {median}), {cell.void} void, {cell.imputed_hours} imputed agent-hours, "
            f"{cell.injected} faults injected",
            where.cell,
            opts.episodes,
        )

    batch.run(todo, run_one)
    return [
        Cell(
            cell=w.cell,
            kind=w.kind,
            family=w.family,
            rate=w.rate,
            status="skipped",
            reason=skipped[w.cell],
        )  # fmt: skip
        if w.cell in skipped
        else measure(w, out / w.cell, agent_ids, out / CLEAN)
        for w in grid
    ]


MD_HEADER = (
    "| cell | exit | whole run | faults injected | episodes counted | median episode | x clean | "
    "imputed agent-hours | void (imputed) | metrics rows per agent | every agent trained | "
    "restarts | metrics = clean |\n" + "|---" * 13 + "|"
)


def _label(c: Cell) -> str:
    return CLEAN if c.kind is None else f"{c.kind} {c.family} {100 * (c.rate or 0):g}%"


def _per_agent(c: Cell) -> str:
    return " ".join(f"{a}:{n}" for a, n in c.rows.items())


def _md_row(c: Cell, timeout_s: float, note: int) -> str:
    if c.status == "skipped":
        return f"| {_label(c)} | skipped ({note}) |" + " - |" * 11
    exit_ = f"timeout ({timeout_s:g} s)" if c.status == "timeout" else str(c.exit_code)
    rows = set(c.rows.values())
    per_agent = str(rows.pop()) if len(rows) == 1 else _per_agent(c)
    same, diff = "", c.metrics_max_rel_diff
    if c.metrics_equal is not None:
        same = "yes" if c.metrics_equal else "no (rows differ)"
        if diff is not None and not c.metrics_equal:
            same = f"no ({diff:.1e})"
    cells = [
        _label(c),
        exit_,
        "-" if c.wall_s is None else f"{c.wall_s:.0f} s",
        str(c.injected),
        str(c.episodes_counted),
        "-" if c.median_episode_s is None else f"{c.median_episode_s:.2f} s",
        "-" if c.ratio is None else f"{c.ratio:.2f}",
        str(c.imputed_hours),
        f"{c.void} ({c.imputed_hours_void})",
        per_agent,
        {True: "yes", False: "no", None: "-"}[c.trained_through],
        str(c.restarts),
        same,
    ]
    return "| " + " | ".join(cells) + " |"


def tables(cells: Sequence[Cell], opts: Options) -> tuple[str, str, str]:
    """(Markdown, CSV, JSON) of the matrix."""
    notes = [c for c in cells if c.status == "skipped"]
    md = [
        f"Fault matrix: {opts.scenario}, {ALGO}, {opts.episodes} episodes x {opts.envs} days, "
        f"seed {opts.seed}, delay {opts.delay_ms:g} ms, cell timeout {opts.timeout_s:g} s.\n",
        MD_HEADER,
        *(_md_row(c, opts.timeout_s, notes.index(c) + 1 if c in notes else 0) for c in cells),
        "",
        "Whole run: `lcdm up` from start to exit (start-up and the start wait included). "
        "Median episode: wall time of the DSO's counted episodes (its `episode done` events); "
        "x clean: that over the clean run's. Imputed agent-hours: of the counted episodes. "
        "Void: void attempts (more than the void share of their agent-hours imputed, or "
        "nobody left to wait for; run again), with their imputed agent-hours. Every agent "
        "trained: each has a metrics row for every counted episode. Metrics = clean "
        "(duplicate, reorder): every metrics row equal to the clean run's (else the largest "
        "relative difference).",
        *(f"\n({i}) {_label(c)}: {c.reason}" for i, c in enumerate(notes, 1)),
    ]
    buf = io.StringIO()
    fields = list(Cell.model_fields)
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    for c in cells:
        row = c.model_dump()
        row["rows"] = _per_agent(c)
        writer.writerow(row)
    doc = {"options": opts.model_dump(), "cells": [c.model_dump() for c in cells]}
    return "\n".join(md) + "\n", buf.getvalue(), json.dumps(doc, indent=1)


def matrix(
    opts: Options,
    kinds: Sequence[str],
    families: Sequence[str],
    rates: Sequence[float],
    out: Path,
    jobs: int = 1,
) -> str:
    """Run what is missing, then write OUT/matrix.md, OUT/matrix.csv, OUT/matrix.json."""
    cells = run_matrix(opts, kinds, families, rates, out, jobs)
    md, table_csv, doc = tables(cells, opts)
    atomic_write_text(out / "matrix.md", md)
    atomic_write_text(out / "matrix.csv", table_csv)
    atomic_write_text(out / "matrix.json", doc)
    return md
