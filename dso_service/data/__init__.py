"""Packaged data of the DSO (``profiles.npz``, read by ``dso_service.profiles``; sources and
licences in README.md here); data only, no code and no imports."""
