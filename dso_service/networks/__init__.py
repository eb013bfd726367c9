"""Network data shipped with the DSO (pandapower JSON, read by ``dso_service.grid``; the
conversion and its choices in README.md here); data only, no code and no imports."""
