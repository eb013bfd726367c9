"""``lcdm view``: a local web page of the feeder fed from the bus (``--run-dir``) or from a
recording (``FILE.mcap``). See docs/design.md#the-view."""
