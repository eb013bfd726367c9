"""deploy.run.usage reads PSS and CPU time from /proc and keeps each process's peak."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from bus_schema import children
from deploy.run.usage import UsageMeter, cpu_s, pss_kib


def test_reads_this_process_and_none_for_an_ended_one() -> None:
    assert (pss := pss_kib(os.getpid())) is not None and pss > 1024  # an interpreter > 1 MiB
    assert (cpu := cpu_s(os.getpid())) is not None and cpu > 0
    child = children.spawn([sys.executable, "-c", "pass"])
    child.wait()
    assert pss_kib(child.pid) is None
    assert cpu_s(child.pid) is None


def test_meter_keeps_the_peak_of_a_growing_process() -> None:
    child = children.spawn(
        [sys.executable, "-c", "import sys; b = bytearray(64 << 20); sys.stdin.read()"],
        stdin=subprocess.PIPE,
    )
    meter = UsageMeter()
    try:
        meter.sample({"grower": os.getpid()})
        meter.sample({"child": child.pid, "gone": None})
        for _ in range(50):  # until the child has touched its 64 MiB
            if (meter.usage["child"].pss_kib or 0) > 64 * 1024:
                break
            time.sleep(0.05)
            meter.sample({"child": child.pid})
        peak = meter.usage["child"].pss_peak_kib
        assert peak is not None and peak > 64 * 1024
    finally:
        child.communicate(b"")
    meter.sample({"child": child.pid})  # gone: the last reading and the peak stay
    assert meter.usage["child"].pss_peak_kib == peak
    assert meter.usage["gone"].pss_kib is None
    assert meter.total_peak_kib() >= peak + (meter.usage["grower"].pss_peak_kib or 0)
