"""Operating the system: scenarios, the router with its generated access control and
credentials, the launcher and supervisor, recording, metrics aggregation, benchmarks and the
``lcdm`` command line.

``deploy`` is the only package that sees a whole scenario; it may import every other lcdm
package (``bus_schema``, ``dso_service``, ``load_agent``) and splits a scenario into each
process's private file; no other lcdm package imports it. See docs/design.md#processes and
docs/design.md#access-control.
"""
