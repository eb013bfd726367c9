"""Built-in scenario files (``ieee33.toml``, ``ieee123.toml``), read by ``deploy.scenario.model``;
data only, no code and no imports."""
