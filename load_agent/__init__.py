"""The flexible-load agent: load models with the feasibility mask, observations, the hybrid
policy, critics, GAE, the CPO step, consensus (53), the learners (CMACPO and its baselines),
the learner interface that they and a plug-in (``--algo module:Class``) implement, and the
agent process.

It may import ``bus_schema`` and third-party packages (numpy, torch, pydantic, zenoh), never
``dso_service`` or ``deploy`` (import-linter enforces it): an agent sees the grid only through
what the DSO publishes. See docs/design.md#learning.
"""
