"""Every lcdm process runs its BLAS on one thread, and so do the processes it starts."""

from __future__ import annotations

import os
import subprocess
import sys

from threadpoolctl import threadpool_info

from bus_schema.blas_threads import BLAS_ENV, one_blas_thread


def test_the_loaded_blas_runs_one_thread_and_children_start_with_one() -> None:
    import numpy as np

    np.linalg.solve(np.eye(3), np.ones(3))  # numpy's BLAS is loaded by now
    one_blas_thread()
    blas = [pool for pool in threadpool_info() if pool["user_api"] == "blas"]
    assert blas, "numpy's BLAS was not found"
    assert all(pool["num_threads"] == 1 for pool in blas)
    assert all(os.environ[var] == "1" for var in BLAS_ENV)
    child = (
        "import numpy, threadpoolctl; "
        "print(max(p['num_threads'] for p in threadpoolctl.threadpool_info() "
        "if p['user_api'] == 'blas'))"
    )
    out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
