"""Fault plans: seeded faults injected into a live deployment (``lcdm up --faults PLAN``).

``plan`` holds the TOML plan model, its validation against a scenario, and its split into
what the supervisor does (process and link faults) and what each process's inbox does
(message faults, ``bus_schema.faults``). The ``*.toml`` files here are example plans.
``supervisor`` fires the process and link faults on the DSO's clock and ``evidence`` counts
what was injected and what it did. Below ``deploy.run`` (which applies a plan), above
``deploy.bus`` and ``deploy.scenario``; the services receive their share of a plan through
their private config, never by importing this. The message-fault matrix, many runs of
``lcdm up``, is an experiment: ``deploy.experiments.fault_matrix``.
"""
