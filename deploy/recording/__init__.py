"""MCAP recordings of the bus: the file format (``format``), the recorder process
(``recorder``), re-publishing (``replay``), re-clearing every hour (``verify``) and the
per-sender audit (``audit``). It never imports ``deploy.run``: the launcher starts the
recorder by its module name."""
