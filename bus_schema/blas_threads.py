"""One BLAS thread per lcdm process.

Every dense linear algebra call here is small (the carbon flow's solve (26) is one n_bus x
n_bus system per day-hour), and a deployment runs a dozen processes on a few cores. A
multi-threaded OpenBLAS wakes its pool for each such call and spins while the other cores are
busy: measured on the 2-core machine (docs/experiments.md "The bus against one process"), one
123-bus solve took 0.63 ms with the default pool against 0.10 ms with one thread, 1.58 ms once
torch was imported, and about 1.7 ms inside the DSO of a running deployment. The result of a
solve does not depend on the pool's size here (the runs before and after give the same
checkpoints), so this is speed only.
"""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits

BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""What BLAS and OpenMP libraries read when they load: set for the ones this process loads
later and for every process it starts."""


def one_blas_thread() -> None:
    """Limit the BLAS and OpenMP pools of this process, and of those it starts, to one thread."""
    for var in BLAS_ENV:
        os.environ[var] = "1"
    threadpool_limits(limits=1)
