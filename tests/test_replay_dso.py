"""``lcdm replay FILE --into dso``: a recording's agents' side played into a fresh DSO over a
real router, in answer to its Signals, and the new clearing compared with the recorded one.

The recording is the session's ``void_run`` (conftest.py: agent-17 killed at hour 12 of
episode 1, its imputed hours voiding that attempt, the episode run again with 17 back). With
the recorded scenario the fresh DSO must clear every hour exactly as recorded, imputation and
verdicts included; with a raised voltage limit the prices must change where the limit binds
and nowhere else, and the bids not at all. The pure parts (cues' timing, the comparison, the
grid changes) are unit tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bus_schema import SignalCleared
from deploy.experiments.replay_dso import ReplayDiff
from deploy.recording.agent_script import Cue, Line, read_script
from deploy.recording.compare import compare_clearings
from deploy.recording.follow import timed
from deploy.recording.format import Recorded, RecordingReader
from deploy.scenario.model import load_scenario
from deploy.view.playback import Beside, Source, dso_samples
from dso_service.grid import load_grid
from dso_service.grid_changes import GridChanges, changed_grid
from dso_service.results import read_results
from tests.runs import lcdm

S = 1_000_000_000  # ns
SCENARIO = load_scenario("ieee33")


def _line(at_s: float, key: str = "lcdm/r/agent/12/bid") -> Line:
    return Line(Recorded(key, "put", int(at_s * S), int(at_s * S)), "12")


def test_a_cue_keeps_its_recorded_delays_scaled_and_the_recorded_order() -> None:
    first = Cue((0, 0, 0, 0), 10 * S, [_line(10.2), _line(10.6)])
    second = Cue((0, 0, 1, 0), 11 * S, [_line(11.1)])
    paced = timed([first, second], now=100.0, last=100.0, rate=2.0)
    assert [d for d, _ in paced] == pytest.approx([100.1, 100.3, 100.3])  # 11.1 s: not before
    assert [line for _, line in paced] == [*first.lines, *second.lines]
    assert [d for d, _ in timed([first], now=100.0, last=101.0, rate=None)] == [101.0, 101.0]


def _cleared(dlmp: list[float], v_min: float, imputed: bool = False) -> SignalCleared:
    a = np.array([dlmp])
    return SignalCleared(
        dlmp_usd_per_mwh=a,
        ci_t_per_mwh=a / 100,
        demand_mw=np.full_like(a, 0.5),
        imputed=np.full(a.shape, imputed),
        not_cleared=np.array([False]),
        shed_mw=np.zeros_like(a),
        v_pu_min=np.array([v_min]),
    )


def test_clearings_compared_hour_by_hour() -> None:
    rec = {(0, 0, 0, 0): _cleared([50, 100], 0.94), (0, 0, 1, 0): _cleared([40, 80], 0.96)}
    hours, worst, missing = compare_clearings(dict(rec), rec)
    assert all(h.zero for h in hours) and worst["dlmp"].hours_differing == 0 and not missing
    new = {(0, 0, 0, 0): _cleared([50, 120], 0.95, imputed=True)}
    hours, worst, missing = compare_clearings(new, rec)
    [h] = hours
    assert (h.dlmp.abs, h.dlmp.rel) == pytest.approx((20, 20 / 120))  # of the larger
    assert h.v_min.abs == pytest.approx(0.01) and h.demand.abs == 0
    assert h.imputed_differs == 2 and not h.zero
    assert missing == [(0, 0, 1, 0)] and worst["dlmp"].hours_differing == 1


def test_grid_changes_from_settings() -> None:
    grid = load_grid("ieee33")
    changes = GridChanges.from_settings({"v_min_pu": 0.95, "gen_kind.diesel.b": 300.0})
    new = changed_grid(grid, changes)
    diesel = np.array([k == "diesel" for k in grid.gen_kind])
    assert new.v_min_pu == 0.95 and grid.v_min_pu == 0.93
    assert (new.gen_b_usd_per_mwh[diesel] == 300).all()
    assert (new.gen_b_usd_per_mwh[~diesel] == grid.gen_b_usd_per_mwh[~diesel]).all()
    assert changed_grid(grid, GridChanges()) is grid
    for settings, message in [
        ({"v_mn_pu": 0.9}, "--set v_mn_pu: not a grid field"),
        ({"gen_kind.diesel.b": -1}, "--set gen_kind.diesel.b: Input should be greater"),
        ({"v_min_pu": 0.95, "v_min_pu.x": 1}, "--set v_min_pu.x: v_min_pu is a value"),
    ]:
        with pytest.raises(ValueError, match=message):
            GridChanges.from_settings(settings)
    with pytest.raises(ValueError, match="--set gen_kind.coal: network ieee33 has no unit"):
        changed_grid(grid, GridChanges.from_settings({"gen_kind.coal.b": 1}))
    with pytest.raises(ValueError, match="--set v_min_pu: must be below v_max_pu"):
        changed_grid(grid, GridChanges(v_min_pu=1.1))


def _replay(void_run: Path, run_dir: Path, *args: str) -> ReplayDiff:
    out = lcdm("replay", str(void_run / "bus.mcap"), "--into", "dso", "--run-dir", str(run_dir),
               *args, timeout=240)  # fmt: skip
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    print(out.stdout)
    return ReplayDiff.model_validate_json((run_dir / "replay_diff.json").read_text())


@pytest.mark.integration
def test_the_recorded_scenario_clears_every_hour_as_recorded(
    void_run: Path, tmp_path: Path
) -> None:
    """--max: every recorded hour of every attempt, the void one included, comes out exactly
    as recorded (prices, intensities, demand, imputed flags, voltages, verdicts)."""
    script = read_script(void_run / "bus.mcap")
    assert script.episodes == 3 and script.verdicts == {
        (0, 0): False, (1, 0): True, (1, 1): False, (2, 0): False
    }  # fmt: skip
    imputed = {k: int(c.imputed.sum()) for k, c in script.cleared.items() if c.imputed.any()}
    # more than the void share of 5% of 5 x 24 agent-hours (the kill lands at hour 12 or,
    # under load, a little later: the supervisor follows the DSO's log)
    assert sum(imputed.values()) > 6 and {k[:2] for k in imputed} == {(1, 0)}, imputed
    diff = _replay(void_run, tmp_path / "rp", "--max")
    assert diff.zero and diff.dso_exit == 0 and diff.rate is None
    assert [(h.episode, h.attempt, h.t) for h in diff.hours] == sorted(
        (*k[:2], k[2]) for k in script.cleared
    )
    assert len(diff.hours) == 4 * 24 and not diff.missing_hours and not diff.verdicts_differ
    dso = [json.loads(line) for line in (tmp_path / "rp" / "logs" / "dso.jsonl").open()]
    [void] = [e for e in dso if e["event"].startswith("episode void")]
    assert (void["episode"], void["attempt"]) == (1, 0) and void["imputed_hours"] > 6
    assert not [e for e in dso if e["event"] == "bid deadline passed"]  # 17's token said it


@pytest.mark.integration
def test_the_reference_opf_re_clears_a_fast_path_recording_within_their_agreement(
    void_run: Path, tmp_path: Path
) -> None:
    """--opf reference: the recorded fast-path hours cleared again by the cvxpy reference,
    every one of them, not to the same bits but within the two paths' agreement."""
    diff = _replay(void_run, tmp_path / "ref", "--max", "--opf", "reference")
    assert diff.opf == "reference" and diff.dso_exit == 0
    assert len(diff.hours) == 4 * 24 and not diff.missing_hours and not diff.verdicts_differ
    assert not diff.zero  # another solver: not the same bits
    assert diff.worst["dlmp"].rel < 1e-4 and diff.worst["ci"].rel < 5e-4, diff.worst
    assert all(w.hours_differing == 0 for w in diff.worst.values()), diff.worst


@pytest.mark.integration
def test_a_raised_voltage_limit_moves_the_prices_where_it_binds(
    void_run: Path, tmp_path: Path
) -> None:
    """--set v_min_pu=0.95 at --rate 10: the bids and the imputation stay as recorded; every
    hour clears with the lowest voltage at 0.95 or above; an hour whose recorded lowest
    voltage was well above 0.95 keeps its prices (within the OPF's accuracy), and the hours
    where 0.93 bound differ. Recorded (--record), the what-if is what ``lcdm view --compare``
    shows beside the recording at the same hour: every bus at 0.95 or above."""
    script = read_script(void_run / "bus.mcap")
    what_if = tmp_path / "what-if.mcap"
    diff = _replay(void_run, tmp_path / "rp", "--set", "v_min_pu=0.95", "--rate", "10",
                   "--record", str(what_if))  # fmt: skip
    assert diff.grid_changes.v_min_pu == 0.95 and diff.rate == 10
    assert not diff.zero and not diff.missing_hours and not diff.verdicts_differ
    assert diff.worst["demand"].abs == 0 and all(h.imputed_differs == 0 for h in diff.hours)
    assert diff.worst["dlmp"].rel > 0.01 and diff.worst["v_min"].abs > 0.005
    results = read_results(tmp_path / "rp" / "dso_results.jsonl")  # one row per hour cleared
    assert [(r.episode, r.t) for r in results] == [(h.episode, h.t) for h in diff.hours]
    assert min(min(r.v_pu_min) for r in results) >= 0.95 - 1e-4
    binding = unbound = 0
    for h in diff.hours:
        recorded = float(script.cleared[(h.episode, h.attempt, h.t, h.start)].v_pu_min.min())
        if recorded > 0.955:
            unbound += 1
            assert not h.differs("dlmp") and not h.differs("v_min"), (h, recorded)
        elif recorded < 0.945:
            binding += 1
            assert h.v_min.abs > 0.004, (h, recorded)
    assert binding and unbound, (binding, unbound)
    print(f"v_min 0.95: {binding} hours where the limit binds, {unbound} unbound unchanged")
    lowest = {k: float(c.v_pu_min.min()) for k, c in script.cleared.items()}
    h = min(diff.hours, key=lambda h: lowest[(h.episode, h.attempt, h.t, h.start)])
    shown = []
    for path in (void_run / "bus.mcap", what_if):
        run = RecordingReader(path).read_meta().run
        beside = Beside(Source(dso_samples(path, run), run, path.name), SCENARIO.agent_ids, 33)
        shown.append(beside.follow((h.episode, h.attempt, h.t + 1, h.start)).state)
    for state in shown:
        assert (state.episode, state.attempt, state.hour) == (h.episode, h.attempt, h.t)
        assert state.buses is not None and state.buses.t == h.t
    recorded, changed = (min(v for v in s.buses.vm_pu if v is not None) for s in shown)
    assert recorded < 0.945 and changed >= 0.95 - 1e-4, (recorded, changed)


def test_bad_replay_arguments_are_refused_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from deploy.cli.main import main
    from deploy.recording.format import RecordingMeta, RecordingWriter

    rec = tmp_path / "a.mcap"
    with RecordingWriter(rec, RecordingMeta(run="r1", scenario="ieee33")) as w:
        w.write(Recorded("lcdm/r1/agent/12/bid", "put", 1, 1, b"x"))
    for argv, message in [
        (["--set", "v_min_pu=0.9"], "--set: only with --into dso"),
        (["--record", str(tmp_path / "b.mcap")], "--record: only with --into dso"),
        (["--opf", "reference"], "--opf: only with --into dso"),
        (["--into", "dso", "--keys", "agent/*/bid"], "--keys: not with --into dso"),
        (["--into", "dso", "--rate", "2", "--max"], "--rate and --max: give one"),
        (["--into", "dso", "--set", "vmin=0.9"], "--set vmin: not a grid field"),
        (["--into", "dso"], "the recording holds no episode of the DSO"),
    ]:
        assert main(["replay", str(rec), *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
