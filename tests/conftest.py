"""Fixtures shared by the test modules, and the ``integration`` marker's meaning.

``integration`` (registered in pyproject.toml) marks every test that starts OS processes, a
Zenoh router or a long training run, and the heavy ieee123 OPF validations;
``python -m pytest -m "not integration"`` runs the rest.

Session-scoped, so built once however many modules use them: ``bus_router`` (one router for
the bus tests that just need one), ``baseline_run`` (a fault-free short training that
faulty and repeated runs are compared with) and ``void_run`` (the same with an agent killed,
recorded). A run that a test stops on an event rather than
after a fixed number of episodes uses ``tests.runs.up_until``.

The suite runs on two pytest-xdist workers (``-n 2 --dist loadgroup`` in pyproject.toml; ``-n 0``
runs it in one process): most of an integration test is waiting on deadlines and leases, so two
deployments share the two cores. Each worker builds its own session fixtures. Tests that must
not overlap share an ``xdist_group`` (``netns``: the runs in network namespaces, which also
check that none is left behind), and so do the users of a module-scoped fixture (built once).
The longest tests (``LONGEST``) are collected first, then the other integration tests, so the
long ones start at once and the unit tests fill the workers' last minutes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from bus_schema import ANY_RUN
from bus_schema.blas_threads import one_blas_thread
from tests.runs import REPLAY_RUN, SharedRouter

LONGEST = (  # --durations=25 of a whole-suite run (2026-12-17): 40-80 s each on this machine
    "test_duplicated_reordered_and_delayed_bids_and_signals_change_nothing",
    "test_two_jobs_run_experiments_side_by_side",
    "test_cmacpo_learns_within_the_allowance_and_the_unconstrained_case_exceeds_it",
    "test_a_run_is_reproducible_from_its_seed",
    "test_the_page_follows_a_deployment_in_a_browser",  # 25-40 s here (2026-12-17)
    "test_a_tls_bundle_started_from_its_folders_trains_and_evaluates",  # 40-57 s at load 12
)
"""Started first, so no worker ends the run alone on one of them."""

one_blas_thread()  # as in every lcdm process: the tests' own solves and the processes they start


def _order(item: pytest.Item) -> tuple[bool, bool]:
    name = getattr(item, "originalname", item.name)
    return name not in LONGEST, item.get_closest_marker("integration") is None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=_order)  # stable: the longest, the other integration tests, the rest
    for item in items:  # the users of a module-scoped fixture on one worker: built once
        defs = getattr(item, "_fixtureinfo", None)
        for name in item.fixturenames if defs is not None else ():
            fixture = defs.name2fixturedefs.get(name)
            if fixture and fixture[-1].scope == "module":
                item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}.{name}"))


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch intra-op thread for the test (``pytestmark = pytest.mark.usefixtures(...)``
    in the torch-heavy modules): on this shared machine one thread is several times faster
    than two contended ones."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def bus_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedRouter]:
    """One router for the bus tests that only need one (not those about the router or its
    ACL): the ieee33 roles (DSO, agents 12 17 19 22 25, recorder, and a replay role for
    ``REPLAY_RUN``) under every run. Each test uses a run name of its own, so no message of
    one test reaches another's subscribers."""
    from deploy.bus.router import start_router_process
    from deploy.scenario.model import load_scenario
    from deploy.scenario.processes import speakers

    scn = load_scenario("ieee33")
    run_dir = tmp_path_factory.mktemp("router")
    proc, endpoint = start_router_process(
        scn.agent_ids,
        scn.edges,
        run_dir,
        speakers=speakers(scn.agent_ids),
        run=ANY_RUN,
        replay_run=REPLAY_RUN,
    )
    try:
        yield SharedRouter(run_dir, endpoint)
    finally:
        proc.terminate()
        assert proc.wait(15) == 0, "the shared router did not exit cleanly on SIGTERM"


def _built_once(
    tmp_path_factory: pytest.TempPathFactory,
    worker_id: str,
    name: str,
    build: Callable[[Path], Path],
) -> Path:
    """``build(base)``'s run directory, built once per suite run: under xdist the first worker
    to ask builds it in the workers' shared basetemp while the others wait on a file lock and
    then read it (its ``train_result.json`` says it was built)."""
    from filelock import FileLock

    if worker_id == "master":  # no xdist
        return build(tmp_path_factory.mktemp(name))
    base = tmp_path_factory.getbasetemp().parent / name  # the workers' shared basetemp
    with FileLock(f"{base}.lock"):  # the first worker builds it, the others read it
        if not (base / "run" / "train_result.json").exists():
            base.mkdir(exist_ok=True)
            build(base)
    return base / "run"


@pytest.fixture(scope="session")
def baseline_run(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> Path:
    """A fault-free ieee33 cmacpo run (FAST deadlines, E = 1, 3 episodes, seed 5, no eval,
    TensorBoard scalars in RUN/tb): what the faulty runs of test_fault_behaviours are compared
    with, the first of the two runs test_deployment's reproducibility test compares, and what
    test_tensorboard reads back."""
    from tests.runs import up

    def build(base: Path) -> Path:
        return up(base, "run", 3, None, extra=["--tensorboard", str(base / "run" / "tb")])

    return _built_once(tmp_path_factory, worker_id, "baseline", build)


VOID_PLAN = '[[fault]]\nkind = "kill"\ntarget = "agent-17"\nat_episode = 1\nat_hour = 12\n'


@pytest.fixture(scope="session")
def void_run(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> Path:
    """The baseline's run (seed 5, 3 episodes) with agent-17 killed at hour 12 of episode 1
    and a void share of 5%: its 12 imputed hours void attempt 0, attempt 1 runs the episode
    again with 17 back (a rejoin wait of 60 s: a restart under load took longer than FAST's
    8 s). Recorded into RUN/bus.mcap: test_fault_behaviours' void test reads the run, and
    test_replay_dso replays the recording into a fresh DSO."""
    from tests.runs import up

    def build(base: Path) -> Path:
        timing = {"void_imputed_share": 0.05, "rejoin_deadline_s": 60.0}
        extra = ["--record", str(base / "run" / "bus.mcap")]
        return up(base, "run", 3, VOID_PLAN, timing=timing, extra=extra)

    return _built_once(tmp_path_factory, worker_id, "void", build)
