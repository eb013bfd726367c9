"""Operating the system, in layers (pyproject's import-linter contract; each may import only
those below it): ``cli`` (``lcdm``); ``experiments``; ``run`` (the launcher and supervisor) and
``recording`` (record, replay, verify, audit); ``faults``; ``bus`` (router, access control,
network namespaces); ``scenario`` (the model, meter data and process split).

``deploy`` is the only package that sees a whole scenario; it may import every other lcdm
package (``bus_schema``, ``dso_service``, ``load_agent``) and splits a scenario into each
process's private file; no other lcdm package imports it. See docs/design.md#processes and
docs/design.md#access-control.
"""
