"""Packaged data files of the DSO (profiles.npz; see README.md)."""
