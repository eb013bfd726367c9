"""``lcdm view``: the page served at once, a recording played with pause, seek and speed, and a
live deployment followed over the bus in a real headless Chromium.

The browser test starts a short FAST deployment (E = 1, recorded, its router restarted in
episode 1) and ``lcdm view --run-dir`` beside it, opens the page in Debian's chromium through
selenium and chromedriver, waits until three hours have been cleared, then until an hour after
the router's restart is shown, and checks from the DOM that the shown hour advanced and that
the DLMP the page shows at bus 12 (an agent's) and the DLMP and voltage it shows at bus 32 (no
agent's: from the DSO's per-bus results) are, both times, the ones the DSO published for that
hour (read back from the run's recording); then that the page is still served after the run
ended. A second recording shown beside the first is a pure test of the player.
It skips, saying why, where chromium or chromedriver is absent
(``.ci/run`` installs them).
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bus_schema import (
    BusResults,
    EpisodeStart,
    Signal,
    alive_dso_key,
    buses_key,
    children,
    decode,
    encode,
    episode_key,
    signal_key,
)
from deploy.bus.router import SERVING_FILE
from deploy.cli.main import main
from deploy.recording.format import Recorded, RecordingMeta, RecordingReader, RecordingWriter
from deploy.scenario.model import load_scenario
from deploy.view.live import _phases, _serving_now
from deploy.view.playback import Player, Source, dso_samples
from deploy.view.server import Hub
from dso_service.grid import load_grid
from tests.runs import up_argv

START_S = 2.0  # lcdm view must answer on its URL within this of its start (started alone)
URL_RE = re.compile(r"lcdm view: (http://127\.0\.0\.1:\d+/)")
SCN = load_scenario("ieee33")
RUN = "rview"
N_BUS = 33


def _wait(what: str, cond: Callable[[], Any], timeout_s: float, every_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(every_s)
    raise AssertionError(f"{what}: not within {timeout_s} s")


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read()


def _post(url: str, body: dict[str, Any]) -> tuple[int, bytes]:
    req = urllib.request.Request(url, json.dumps(body).encode(), method="POST")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def _state(url: str) -> dict[str, Any]:
    return json.loads(_get(url + "state"))


class View:
    """``lcdm view ARGS`` as a process: its URL, found on its stdout."""

    def __init__(self, *args: str) -> None:
        self.t0 = time.monotonic()
        self.proc = children.spawn(
            [sys.executable, "-m", "deploy.cli", "view", "--port", "0", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        m = URL_RE.search(line)
        assert m, f"no URL printed: {line!r} {self.proc.stderr.read() if self.proc.stderr else ''}"
        self.url = m.group(1)
        self.serving_s = _wait("the page", self._answers, 30.0, 0.01)

    def _answers(self) -> float | None:
        try:
            _get(self.url)
        except OSError:
            return None
        return time.monotonic() - self.t0

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


# -- a recording made here: episode 0, hours 0..2 of horizon 3, one Signal per 0.2 s --------


def _signal(t: int, run: str = RUN, price: float = 0.0) -> Signal:
    """Signal(t): DLMP 10 t + ``price`` at every agent bus for hour t - 1."""
    a = len(SCN.agent_ids)
    cleared = None
    if t > 0:
        cleared = {
            "dlmp_usd_per_mwh": np.full((1, a), 10.0 * t + price),
            "ci_t_per_mwh": np.full((1, a), 0.5),
            "demand_mw": np.full((1, a), 1.0),
            "imputed": np.zeros((1, a), bool),
            "not_cleared": np.zeros(1, bool),
            "shed_mw": np.zeros((1, a)),
            "v_pu_min": np.full(1, 0.96),
        }
    forecast = None
    if t < 3:
        forecast = {
            "hour_of_day": t,
            "price_usd_per_mwh": np.full(1, 40.0),
            "grid_ci_t_per_mwh": np.full(1, 0.5),
            "res_avail_mw": np.zeros((1, 0)),
        }
    return Signal(
        run=run, episode=0, t=t, horizon=3, agent_ids=SCN.agent_ids, cleared=cleared,
        forecast=forecast,
    )  # fmt: skip


def _buses(t: int, run: str = RUN, price: float = 0.0) -> BusResults:
    """Hour t at every bus b: voltage 1 - b / 1000, DLMP 10 (t + 1) + price + b / 8."""
    b = np.arange(N_BUS, dtype=np.float32)[None, :]
    return BusResults(
        run=run, episode=0, t=t, vm_pu=1 - b / 1000, dlmp_usd_per_mwh=10 * (t + 1) + price + b / 8,
        ci_t_per_mwh=np.full((1, N_BUS), 0.5, np.float32), not_cleared=np.zeros(1, bool),
    )  # fmt: skip


def _record(path: Path, run: str, price: float, gap_ns: int) -> Path:
    """The DSO's side of one episode (and a bid, which the view never reads), a Signal every
    ``gap_ns`` and each hour's per-bus results just after (same log time) the Signal that
    clears it."""
    t0 = 1_000_000_000_000
    start = EpisodeStart(run=run, episode=0, split="train", days=np.array([3]), seed=1, horizon=3)
    with RecordingWriter(path, RecordingMeta(run=run, scenario="ieee33", algo="cmacpo")) as w:
        w.write(Recorded(f"lcdm/{run}/alive/agent/12", "liveliness", t0 - 10**9, t0, alive=True))
        w.write(Recorded(alive_dso_key(run), "liveliness", t0, t0, alive=True))
        w.write(Recorded(episode_key(run), "put", t0, t0, encode(start)))
        for t in range(4):
            ns = t0 + (t + 1) * gap_ns
            w.write(Recorded(signal_key(run), "put", ns, ns, encode(_signal(t, run, price))))
            if t > 0:
                msg = encode(_buses(t - 1, run, price))
                w.write(Recorded(buses_key(run), "put", ns, ns, msg))
        w.write(Recorded(f"lcdm/{run}/agent/12/bid", "put", ns, ns, b"not the view's"))
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("view") / "rec.mcap", RUN, 0.0, 200_000_000)


def test_playback_follows_the_clock_and_pause_seek_and_rate_move_it(recording: Path) -> None:
    samples = dso_samples(recording, RUN)
    kinds = ["signal", *["signal", "buses"] * 3]
    assert [s.key.rsplit("/", 1)[1] for s in samples] == ["dso", "episode", *kinds]
    assert [s.offset_s for s in samples] == pytest.approx([0, 0, 0.2, 0.4, 0.4, 0.6, 0.6, 0.8, 0.8])
    hub = Hub()
    p = Player(samples, RUN, SCN, hub, stop=None, returns=lambda: {0: -7.0})  # type: ignore[arg-type]
    p.control({"action": "pause"})
    p.control({"action": "seek", "value": 0.5})  # Signals 0 and 1 (0.2, 0.4 s)
    doc = json.loads(hub.latest()[1])
    assert doc["playback"] == {"position_s": 0.5, "duration_s": 0.8, "rate": 1.0, "playing": False}
    assert doc["state"]["hour"] == 0 and doc["state"]["dso_alive"] is True
    assert doc["state"]["dlmp_usd_per_mwh"] == [10.0] * 5
    buses = doc["state"]["buses"]  # every bus, the non-agent ones too
    assert (buses["t"], buses["dlmp_usd_per_mwh"][5]) == (0, 10.625)
    assert buses["vm_pu"][32] == float(np.float32(1 - np.float32(32) / 1000))  # float32 exact
    p.control({"action": "seek", "value": 0.8})
    assert json.loads(hub.latest()[1])["state"]["episodes"][0]["return_usd"] == -7.0
    p.control({"action": "seek", "value": 0.1})  # backwards: rebuilt from the start
    doc = json.loads(hub.latest()[1])["state"]
    assert doc["hour"] is None and doc["episodes"] == [] and doc["episode"] == 0
    p.control({"action": "rate", "value": 4.0})
    p.control({"action": "play"})
    time.sleep(0.3)  # the clock runs at 4x: 0.1 + 4 x 0.3 s passes the end (0.8 s)
    p.control({"action": "rate", "value": 4.0})
    doc = json.loads(hub.latest()[1])
    assert doc["playback"]["playing"] is False and doc["playback"]["position_s"] == 0.8
    assert doc["state"]["hour"] == 2
    for bad, match in [
        ({"action": "seek", "value": 9}, "seek: value 9.0 outside 0..0.8"),
        ({"action": "rate", "value": 0}, "rate: value 0.0 must be"),
        ({"action": "jump"}, "action: 'jump'"),
    ]:
        with pytest.raises(ValueError, match=match):
            p.control(bad)


def test_a_second_recording_is_shown_beside_at_the_same_hour(
    recording: Path, tmp_path: Path
) -> None:
    # the what-if: another run id, prices 100 $/MWh higher, cleared four times as fast
    what_if = _record(tmp_path / "what-if.mcap", "rwhatif", 100.0, 50_000_000)
    hub = Hub()
    beside = Source(dso_samples(what_if, "rwhatif"), "rwhatif", "what-if.mcap")
    p = Player(dso_samples(recording, RUN), RUN, SCN, hub, stop=None, label="rec.mcap",  # type: ignore[arg-type]
               beside=beside)  # fmt: skip
    p.control({"action": "pause"})

    def shown(at_s: float) -> tuple[dict[str, Any], dict[str, Any]]:
        p.control({"action": "seek", "value": at_s})
        doc = json.loads(hub.latest()[1])
        assert (doc["label"], doc["beside"]["label"]) == ("rec.mcap", "what-if.mcap")
        return doc["state"], doc["beside"]["state"]

    ours, theirs = shown(0.5)  # the recording's hour 0 (Signal 1 at 0.4 s): the what-if's too
    assert (ours["hour"], theirs["hour"], theirs["run"]) == (0, 0, "rwhatif")
    assert (ours["dlmp_usd_per_mwh"][0], theirs["dlmp_usd_per_mwh"][0]) == (10.0, 110.0)
    assert theirs["buses"]["t"] == 0 and theirs["buses"]["dlmp_usd_per_mwh"][5] == 110.625
    ours, theirs = shown(0.8)
    assert theirs["hour"] == 2 and [r["emission_t"] for r in theirs["episodes"]] == [7.5]
    ours, theirs = shown(0.1)  # backwards: both from the start, before any hour
    assert ours["hour"] is None and theirs["hour"] is None and theirs["buses"] is None


def test_the_follower_takes_the_latest_phase_whose_router_serves(tmp_path: Path) -> None:
    phases = _phases(tmp_path, "r1")
    assert [(p.run, p.split) for p in phases] == [("r1", "train"), ("r1-eval", "eval")]
    assert _serving_now(phases) is None  # no router yet: wait
    (tmp_path / "zenoh").mkdir()
    (tmp_path / "zenoh" / SERVING_FILE).write_text("train router")
    assert _serving_now(phases) == (phases[0], "train router")
    assert phases[0].config == tmp_path / "zenoh" / "view.json5"
    (tmp_path / "eval" / "zenoh").mkdir(parents=True)
    (tmp_path / "eval" / "zenoh" / SERVING_FILE).write_text("eval router")
    assert _serving_now(phases) == (phases[1], "eval router")


def test_the_command_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["view"]) == 2
    assert "give a recording FILE.mcap, --run-dir DIR of a deployment" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "none.mcap")]) == 2
    assert "none.mcap: no such recording" in capsys.readouterr().err
    assert main(["view", "--run-dir", str(tmp_path), "--port", "70000"]) == 2
    assert "--port: 70000 is not a port number" in capsys.readouterr().err
    (tmp_path / "b.mcap").write_bytes(b"")
    assert main(["view", "--run-dir", str(tmp_path), "--compare", str(tmp_path / "b.mcap")]) == 2
    assert "--compare: needs a recording FILE.mcap" in capsys.readouterr().err
    assert main(["view", "--run", "r1"]) == 2
    assert "--run, --network, --agents: only with --zenoh-config" in capsys.readouterr().err
    config = tmp_path / "view.json5"
    config.write_text("{}")
    assert main(["view", "--zenoh-config", str(config), "--run", "r1"]) == 2
    assert "--zenoh-config: needs --run, --network and --agents" in capsys.readouterr().err
    assert main(["view", "--zenoh-config", str(config), "--run-dir", str(tmp_path)]) == 2
    assert "--zenoh-config: not with FILE or --run-dir" in capsys.readouterr().err


@pytest.mark.integration
def test_a_recording_is_served_at_once_offline_and_controlled_from_the_page(
    recording: Path,
) -> None:
    v = View(str(recording))
    try:
        assert v.serving_s < START_S, f"the page answered {v.serving_s:.2f} s after the start"
        page = _get(v.url).decode()
        assert '<script src="/plotly.min.js">' in page and "http" not in page.split("<body>")[0]
        assert _get(v.url + "plotly.min.js").startswith(b"/**")  # from the plotly package
        doc = _wait("the recording loaded", lambda: _state(v.url).get("playback"), 30.0)
        assert doc["duration_s"] == pytest.approx(0.8)
        status, body = _post(v.url + "control", {"action": "seek", "value": 0.3})
        assert status == 200
        status, body = _post(v.url + "control", {"action": "pause"})
        state = json.loads(body)
        assert state["playback"]["playing"] is False
        hour = state["state"]["hour"]
        time.sleep(0.5)
        assert _state(v.url)["state"]["hour"] == hour  # paused: the clock stands still
        status, body = _post(v.url + "control", {"action": "seek", "value": 99})
        assert status == 400 and b"seek: value 99.0" in body
        # Played from the start, the stream carries every cleared hour (one per 0.2 s).
        hours, played = set(), False
        with urllib.request.urlopen(v.url + "events", timeout=10) as stream:
            _post(v.url + "control", {"action": "seek", "value": 0.0})
            _post(v.url + "control", {"action": "play"})
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                line = stream.readline()
                if line.startswith(b"data: "):
                    doc = json.loads(line[6:])
                    played = played or doc["playback"]["playing"]
                    if played:
                        hours.add(doc["state"]["hour"])
                        if not doc["playback"]["playing"]:
                            break
        assert {0, 1, 2} <= hours, hours
    finally:
        assert v.stop() == 0


# -- live, in a real browser ------------------------------------------------------------------


def _browser() -> Any:
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver is None:
        pytest.skip(
            "needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1200"):  # fmt: skip
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=opts)


_SHOWN = """
const h = document.getElementById("hour"), r = document.getElementById("agent-12");
const b = document.getElementById("bus-value").dataset;
return r === null ? null : {
  cleared: Number(document.getElementById("hours-cleared").textContent),
  hour: [h.dataset.episode, h.dataset.attempt, h.dataset.hour, h.textContent],
  row: [r.dataset.episode, r.dataset.attempt, r.dataset.hour, r.dataset.dlmp,
        r.cells[1].textContent],
  bus: [b.episode, b.attempt, b.hour, b.bus, b.dlmp, b.vm],
};
"""


def _choose(browser: Any, mode: str) -> None:
    """Pick ``mode`` in the colour selector as a user would (its change event fires)."""
    browser.execute_script(
        'const s = document.getElementById("colour"); s.value = arguments[0];'
        's.dispatchEvent(new Event("change"));',
        mode,
    )


def _diagram_text(browser: Any) -> str:
    return str(browser.execute_script('return document.getElementById("diagram").textContent'))


def _published_dlmp(recording: Path, episode: int, attempt: int, hour: int, agent: str) -> float:
    """The DLMP at ``agent``'s bus of the first day that the DSO published for ``hour``."""
    for s in RecordingReader(recording):
        if s.kind == "put" and s.key.endswith("/dso/signal"):
            msg = decode(s.key, s.payload)
            assert isinstance(msg, Signal)
            if (msg.episode, msg.attempt, msg.t) == (episode, attempt, hour + 1) and msg.cleared:
                return float(msg.cleared.dlmp_usd_per_mwh[0, msg.agent_ids.index(agent)])
    raise AssertionError(f"no Signal of episode {episode} attempt {attempt} hour {hour + 1}")


def _published_bus(recording: Path, episode: int, attempt: int, hour: int) -> BusResults:
    """The per-bus results the DSO published for ``hour``."""
    for s in RecordingReader(recording):
        if s.kind == "put" and s.key.endswith("/dso/buses"):
            msg = decode(s.key, s.payload)
            assert isinstance(msg, BusResults)
            if (msg.episode, msg.attempt, msg.t) == (episode, attempt, hour):
                return msg
    raise AssertionError(f"no BusResults of episode {episode} attempt {attempt} hour {hour}")


def _shown(shown: dict[str, Any]) -> dict[str, Any] | None:
    """``shown`` if the page shows an hour and a bus's (not the moment a new attempt began),
    else None."""
    return shown if "" not in (shown["hour"][2], shown["row"][2], shown["bus"][2]) else None


def _after_restart(shown: dict[str, Any]) -> bool:
    """An hour of episode 2 or later: after the router's restart in episode 1 and after every
    process had reconnected (episode 1 had to end with every agent's Ready), so the recorder
    holds the Signal the page shows."""
    return shown["hour"][0] != "" and int(shown["hour"][0]) >= 2


@pytest.fixture
def browser() -> Iterator[Any]:
    b = _browser()
    try:
        yield b
    finally:
        b.quit()


RESTART_ROUTER = '[[fault]]\nkind = "restart-router"\nat_episode = 1\nat_hour = 4\n'
"""The router killed and started again by the supervisor in episode 1: the view reconnects."""


@pytest.mark.integration
def test_the_page_follows_a_deployment_in_a_browser(tmp_path: Path, browser: Any) -> None:
    rec = tmp_path / "run.mcap"
    argv = up_argv(tmp_path, "run", 40, RESTART_ROUTER, extra=["--record", str(rec)])
    up = children.spawn(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    view = View("--run-dir", str(tmp_path / "run"))
    try:
        try:
            print(f"\nlcdm view answered {view.serving_s:.2f} s after its start, beside lcdm up")
            browser.get(view.url)
            first = _wait(
                "three hours cleared on the page (and one of them shown)",
                lambda: (s := browser.execute_script(_SHOWN)) and s["cleared"] >= 3 and _shown(s),
                150.0,
            )
            later = _wait(
                "an hour shown after the router's restart in episode 1 (episode 2 or later)",
                lambda: (s := browser.execute_script(_SHOWN)) and _after_restart(s) and _shown(s),
                120.0,
            )
        finally:
            up.send_signal(signal.SIGTERM)
            up.communicate(timeout=120)
        result = json.loads((tmp_path / "run" / "train_result.json").read_text())
        assert result["restarts"]["router"] == 1
        assert int(first["hour"][0]) <= 1, first  # the page showed hours before the restart too
        bus_names = load_grid("ieee33").bus_names
        for shown in (first, later):
            episode, attempt, hour, dlmp, text = shown["row"]
            published = _published_dlmp(rec, int(episode), int(attempt), int(hour), "12")
            assert float(dlmp) == published, (shown, published)  # the very number published
            assert text == f"{published:.2f}"
            # the bus shown (the feeder's far end) is no agent's: its values are dso/buses'
            episode, attempt, hour, bus, dlmp, vm = shown["bus"]
            assert bus not in SCN.agent_ids, shown
            msg = _published_bus(rec, int(episode), int(attempt), int(hour))
            i = bus_names.index(bus)
            assert (float(dlmp), float(vm)) == (msg.dlmp_usd_per_mwh[0, i], msg.vm_pu[0, i])
        # The deployment has ended: the page is still served and shows what it had.
        _wait("the DSO gone", lambda: _state(view.url)["state"]["dso_alive"] is False, 30.0)
        assert view.proc.poll() is None
        assert browser.execute_script(_SHOWN)["cleared"] >= later["cleared"]
        _choose(browser, "ci")  # the selector recolours the buses
        _wait("the intensity scale", lambda: "intensity t/MWh" in _diagram_text(browser), 30.0)
        _choose(browser, "voltage")
        if _state(view.url)["state"]["buses"] is not None:  # every bus has a voltage now
            _wait("the voltage scale", lambda: "voltage p.u." in _diagram_text(browser), 30.0)
            assert browser.find_element("id", "colour-note").text == ""
        else:  # the run ended between an attempt's first Signal and its first dso/buses
            note = lambda: browser.find_element("id", "colour-note").text  # noqa: E731
            _wait("the note: no voltages", lambda: "by voltage none" in note(), 30.0)
        _choose(browser, "dlmp")
        _wait("the DLMP scale", lambda: "DLMP $/MWh" in _diagram_text(browser), 30.0)
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors  # no script error, no resource missing
    finally:
        assert view.stop() == 0
