"""``lcdm up`` and ``lcdm eval``: one phase of a local multi-process deployment (``phase``),
from the run spec (``spec``), the per-process private files (``private_files``) and the phase's
directory layout (``layout``), supervised (``supervised``), with what it writes
(``deployment``, ``usage``, ``metrics``); ``batch`` runs many ``lcdm up`` at once."""
