"""A scenario and everything read from it: the model and its built-in files (``model``,
``builtin/``), the agents' meter data (``meters``, ``data/``) and the processes it is split
into (``processes``). The bottom of ``deploy``: it imports no other part of it."""
