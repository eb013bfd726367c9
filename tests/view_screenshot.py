"""The screenshot in docs/view.png: ``lcdm view`` playing a recording (and a second one beside
it), paused at a chosen moment, taken in headless Chromium as the browser test drives it.

Usage: ``python -m tests.view_screenshot A.mcap OUT.png [--compare B.mcap] [--run-dir DIR]
[--at S] [--colour dlmp|ci|voltage]`` (``--at``: seconds into A's playback; ``--run-dir``: A's
run directory, for the team's return).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tests.test_view import View, _browser, _choose, _post, _state, _wait

TITLES = {"dlmp": "DLMP $/MWh", "ci": "intensity t/MWh", "voltage": "voltage p.u."}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--compare", type=Path, default=None)
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument("--at", type=float, default=None, help="seconds into the playback")
    parser.add_argument("--colour", choices=list(TITLES), default="voltage")
    a = parser.parse_args()
    args = [str(a.recording), *(["--compare", str(a.compare)] if a.compare else [])]
    args += ["--run-dir", str(a.run_dir)] if a.run_dir else []
    view = View(*args)
    browser = _browser()
    try:
        playback = _wait("the recording loaded", lambda: _state(view.url).get("playback"), 60.0)
        _post(view.url + "control", {"action": "pause"})
        at = playback["duration_s"] / 2 if a.at is None else a.at
        _post(view.url + "control", {"action": "seek", "value": at})
        browser.set_window_size(1280, 1250)
        browser.get(view.url)
        _choose(browser, a.colour)
        text = 'return document.getElementById("diagrams").textContent'  # the colour bar's title
        _wait("the diagram", lambda: TITLES[a.colour] in browser.execute_script(text), 30.0)
        browser.save_screenshot(str(a.out))
        print(f"{a.out}: {args} at {at:.1f} s, coloured by {a.colour}")
    finally:
        browser.quit()
        view.stop()


if __name__ == "__main__":
    main()
