"""``lcdm replay FILE --into dso``: a fresh DSO clears a recording's bids again, and how its
clearing differs from the recorded one, hour by hour.

It starts a router of its own (with the replay role, ``deploy.bus``) and a fresh DSO process
(its private config from ``deploy.run.private_files.dso_config``: the scenario's network,
timing and connection limits, the recording's seed, E, groups and split, and the what-if
``GridChanges``), then plays the recorded agents' side into it in answer to its messages
(``deploy.recording.follow``) and compares every hour of the new DSO's Signals with the
recorded ones (``deploy.recording.compare``). With the recorded scenario and no change the
difference is exactly 0: same bids, same imputation, same deterministic OPF (on the path the
recorded DSO cleared on; on the other, the two paths' agreement, docs/experiments.md#fast-opf).
With a changed scenario or grid it is the what-if: the agents' bids are held as recorded (they
do not react to the new prices), so it shows what the same demand costs and emits on the
changed grid.
With ``record`` a recorder process records the replayed run (the bids played and everything
the new DSO published, its per-bus results among them), which ``lcdm view RECORDED --compare
OUT`` shows beside the recording.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

from pydantic import BaseModel, Field

from bus_schema.jsonlog import setup_logging
from bus_schema.session import Bus
from deploy.bus.router import Transport, start_router_process
from deploy.recording.agent_script import read_script
from deploy.recording.compare import HourDiff, Worst, compare_clearings
from deploy.recording.follow import FollowOptions, follow_dso
from deploy.run.layout import Phase
from deploy.run.phase import recorder_argv, wait_for_recorder
from deploy.run.private_files import dso_config, write_private
from deploy.run.supervised import Supervised
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers
from dso_service.grid import load_grid
from dso_service.grid_changes import GridChanges, changed_grid
from dso_service.opf_paths import OPFPath

REPORT_FILE = "replay_diff.json"


class ReplayDiff(BaseModel):
    """What ``lcdm replay --into dso`` found: per hour and in the worst hour, how the fresh
    DSO's clearing differs from the recorded one."""

    file: str
    scenario: str
    grid_changes: GridChanges
    opf: OPFPath = Field("fast", description="the OPF path the fresh DSO cleared on")
    run: str
    seed: int
    rate: float | None = Field(description="the pace (None: --max)")
    episodes: int = Field(description="counted episodes replayed")
    hours: list[HourDiff]
    worst: dict[str, Worst] = Field(description="per quantity, over every compared hour")
    missing_hours: list[tuple[int, int, int, int]] = Field(
        description="recorded hours (episode, attempt, t, start) the new DSO did not clear"
    )
    verdicts_differ: list[tuple[int, int]] = Field(
        description="attempts (episode, attempt) void in one clearing and not in the other"
    )
    sent: int = Field(description="agent-side messages played")
    resent: int = Field(description="bids and Ready sent again on the new DSO's repeats")
    dso_exit: int
    wall_s: float

    @property
    def zero(self) -> bool:
        """The new clearing is the recorded one, exactly."""
        return (
            bool(self.hours)
            and all(h.zero for h in self.hours)
            and not self.missing_hours
            and not self.verdicts_differ
        )


def replay_into_dso(
    path: Path,
    run_dir: Path,
    follow: FollowOptions,
    scenario: str | None = None,
    changes: GridChanges | None = None,
    seed: int | None = None,
    report: Callable[[str], None] = lambda _m: None,
    record: Path | None = None,
    transport: Transport = "tcp",
    opf: OPFPath = "fast",
) -> ReplayDiff:
    """Replay ``path``'s agents' side into a fresh DSO of ``scenario`` (default the
    recording's) with ``changes`` to its grid, clearing on the ``opf`` path, over
    ``transport`` (tls: the replay and the DSO each with a certificate of a CA made here); its
    files go under ``run_dir``; ``record``: record the replayed run there."""
    script = read_script(path)
    meta = script.meta
    if seed is None:
        if not meta.seed:
            raise ValueError(
                f"--seed: {path} does not name its run's seed (recorded before lcdm kept it): "
                "give the seed of the recorded run"
            )
        seed = int(meta.seed)
    name = scenario or meta.scenario
    if not name:
        raise ValueError(f"--scenario: {path} does not name its scenario: give it")
    scn = load_scenario(name)
    first = script.first
    if scn.agent_ids != script.agent_ids or scn.horizon != first.horizon:
        raise ValueError(
            f"--scenario {name}: agents {scn.agent_ids} and horizon {scn.horizon}, but the "
            f"recording has {script.agent_ids} and {first.horizon}"
        )
    changes = changes or GridChanges()
    changed_grid(load_grid(scn.network), changes)  # a bad change fails here, not in the DSO
    phase = Phase(Path(run_dir), first.split)
    if phase.dso_state.exists() and any(phase.dso_state.iterdir()):
        raise ValueError(f"--run-dir {run_dir}: holds a DSO's state already; use a new one")
    for d in (phase.private, phase.logs):
        d.mkdir(parents=True, exist_ok=True)
    phase.private.chmod(0o700)
    run = follow.run or meta.run
    cfg = dso_config(
        scn,
        run=run,
        zenoh_config=phase.dir / "zenoh" / "dso.json5",
        episodes=script.episodes,
        n_envs=first.n_envs,
        split=first.split,
        seed=seed,
        clear_groups=len(first.group_sizes or [first.n_envs]),
        state_dir=phase.dso_state,
        results_file=phase.dso_results,
        log_file=phase.logs / "dso.jsonl",
        grid_changes=changes,
        opf=opf,
    )
    config = write_private(phase.private / "dso.json", cfg)
    logger = setup_logging("replay", phase.logs / "replay.jsonl")
    started = time.monotonic()
    router, _ = start_router_process(
        scn.agent_ids, scn.edges, phase.dir, speakers=speakers(scn.agent_ids, meta.algo or None),
        run=run, replay_run=run, transport=transport,
    )  # fmt: skip
    dso = Supervised(
        "dso",
        [sys.executable, "-m", "dso_service", "--config", str(config)],
        phase.logs / "dso.stderr",
        max_restarts=0,
    )
    recorder = None
    if record is not None:
        argv = recorder_argv(phase, run, Path(record), name, meta.algo, seed)
        recorder = Supervised("recorder", argv, phase.logs / "recorder.stderr", max_restarts=0)
    exit_codes: list[int] = []

    def ended() -> bool:
        if not exit_codes and (code := dso.poll(report)) is not None:
            exit_codes.append(code)
        return bool(exit_codes)

    try:
        if recorder is not None:  # hearing everything before the first token is played
            recorder.start()
            wait_for_recorder(phase)
        dso.start()
        with Bus(phase.dir / "zenoh" / "replay.json5") as bus:
            followed = follow_dso(script, bus.session, follow, logger, ended, report)
    finally:
        if not exit_codes:  # stopped early (diverged, interrupted): the DSO goes too
            dso.stop()
        if recorder is not None and recorder.stop() != 0:
            report(f"recorder: exited with {recorder.exit_codes[-1]} ({phase.logs})")
        router.terminate()
        router.wait(20)
    recorded = {k: c for k, c in script.cleared.items() if k[0] < script.episodes}
    hours, worst, missing = compare_clearings(followed.cleared, recorded)
    return ReplayDiff(
        file=str(path),
        scenario=name,
        grid_changes=changes,
        opf=opf,
        run=run,
        seed=seed,
        rate=None if follow.max_speed else follow.rate,
        episodes=script.episodes,
        hours=hours,
        worst=worst,
        missing_hours=missing,
        verdicts_differ=sorted(
            k
            for k, void in script.verdicts.items()
            if k[0] < script.episodes and followed.verdicts.get(k, void) != void
        ),
        sent=followed.sent,
        resent=followed.resent,
        dso_exit=exit_codes[0],
        wall_s=round(time.monotonic() - started, 3),
    )
