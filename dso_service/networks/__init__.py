"""Network data shipped with the DSO: pandapower JSON files, see README.md here."""
