"""How fast ``lcdm view`` starts: seconds from its spawn to the page answering, and to the
first document that carries the feeder (scenario, grid and layout loaded), as medians.

Usage: ``python -m tests.measure_view_start RECORDING.mcap RUN_DIR [--runs N]`` (a recording
and a run directory of the same run, e.g. ``lcdm up --record R.mcap --run-dir R``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from tests.test_view import View, _state


def measure(args: list[str], runs: int) -> tuple[list[float], list[float]]:
    serving, feeder = [], []
    for _ in range(runs):
        view = View(*args)
        serving.append(view.serving_s)
        while not _state(view.url).get("feeder"):
            time.sleep(0.01)
        feeder.append(time.monotonic() - view.t0)
        assert view.stop() == 0
    return serving, feeder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--runs", type=int, default=7)
    a = parser.parse_args()
    for args in ([str(a.recording)], ["--run-dir", str(a.run_dir)]):
        serving, feeder = measure(args, a.runs)
        print(
            f"lcdm view {' '.join(args)}: page served in a median "
            f"{statistics.median(serving):.2f} s ({min(serving):.2f}-{max(serving):.2f}); "
            f"feeder in a median {statistics.median(feeder):.2f} s (max {max(feeder):.2f})"
        )


if __name__ == "__main__":
    main()
