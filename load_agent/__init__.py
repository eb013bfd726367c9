"""The flexible-load agent: load models with the feasibility mask, observations, the hybrid
policy, critics, GAE, the CPO step, consensus (53), the learners (CMACPO and its baselines)
and the agent process.

It may import ``bus_schema`` and third-party packages (numpy, torch, pydantic, zenoh), never
``dso_service`` or ``deploy`` (import-linter enforces it): an agent sees the grid only through
what the DSO publishes. See docs/design.md#learning.
"""
