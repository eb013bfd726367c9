"""The ``lcdm`` command line (``deploy.cli.main``), one module per verb group; ``python -m
deploy.cli`` runs it too. The top layer of ``deploy``: it may import every other part."""
