"""Fault plans: seeded faults injected into a live deployment (``lcdm up --faults PLAN``).

``plan`` holds the TOML plan model, its validation against a scenario, and its split into
what the supervisor does (process and link faults) and what each process's inbox does
(message faults, ``bus_schema.faults``). The ``*.toml`` files here are example plans.
Part of ``deploy``: it may import ``bus_schema`` and the rest of ``deploy``; the services
receive their share of a plan through their private config, never by importing this.
"""
