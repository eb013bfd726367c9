"""The distribution system operator: grid model, SOCP DistFlow OPF with DLMP, carbon emission
flow, the DSO's profile data, hourly market clearing, and the DSO process that is the clock of
every episode.

It may import ``bus_schema`` and third-party packages (numpy, scipy, cvxpy, clarabel,
pandapower, pydantic, zenoh), never ``load_agent`` or ``deploy`` (import-linter enforces it):
the DSO knows nothing of an agent but its bus and its bids. See docs/design.md#grid-model and
docs/design.md#episode-protocol.
"""
