"""Deployments across machines: ``lcdm sites plan`` writes one folder per party (``plan``),
``lcdm sites check`` validates one (``check``). Above ``deploy.run`` and ``deploy.bus``."""
