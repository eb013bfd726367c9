"""Experiments on the system: the in-process market (``market``), simulator (``simulate``),
PettingZoo env (``pettingzoo_env``, the optional extra ``env``) and references (``oracle``),
scenario generation (``scale_out``), the paper's tables (``reproduce``), figures, benchmarks
over the bus (``bench_train``, ``bench_scale``) and the message-fault matrix
(``fault_matrix``). ``market``, ``oracle``, ``pettingzoo_env``, ``simulate`` and ``scale_out``
never import the deployment (``deploy.run``, ``deploy.bus``, ``deploy.faults``)."""
