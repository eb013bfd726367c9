"""The names of the OPF paths (light: the launcher and the configs import it without the
solver stack; ``dso_service.opf_choice.make_opf`` builds them)."""

from __future__ import annotations

from typing import Literal

OPFPath = Literal["fast", "reference"]
OPF_PATHS: tuple[OPFPath, ...] = ("fast", "reference")
DEFAULT_THREADS = 2
"""Worker threads of the fast path: the machine's two cores (results do not depend on it)."""
