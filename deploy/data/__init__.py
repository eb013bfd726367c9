"""Packaged data files of the launcher (meters.npz, the agents' meter data; see README.md)."""
