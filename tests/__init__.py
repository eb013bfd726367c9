"""The lcdm test suite, a package so that tests import their helpers by name
(``from tests.harness import SyntheticGrid``).

Helpers are modules here: ``harness`` (synthetic market for the learners, driven by the
package's ``load_agent.episode_loop``), ``grid_fixtures`` (synthetic operating hours for the
OPF), ``bus_procs`` (a scripted bus client process) and ``runs`` (``lcdm up`` to the end or
until an event, and readers of a run's logs and metrics). Shared fixtures are in
``conftest.py``: the session's router and fault-free baseline run among them. Tests marked
``integration`` start OS processes, a router or a long training, or are the heavy ieee123 OPF
validations; ``python -m pytest -m "not integration"`` is the fast lane. No package outside
``tests`` imports from here.
"""
