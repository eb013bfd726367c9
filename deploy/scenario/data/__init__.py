"""Packaged data of the launcher (``meters.npz``, the agents' private meter data, read by
``deploy.scenario.meters``; see README.md here); data only, no code and no imports."""
