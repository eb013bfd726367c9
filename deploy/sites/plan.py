"""``lcdm sites plan``: one folder per party of a deployment across machines.

Each party (the router, the DSO, each agent process, the recorder, the replay, the view) gets
a folder holding its Zenoh config, its private config (the DSO's and each agent's share of the
scenario), only its own credentials (a password, or over TLS its key and certificate and the
CA's certificate), the one command that starts it there (``start.sh``, run from the folder)
and a systemd unit doing the same from ``<install-dir>/<party>``. Every path in a folder is
relative to it: the process runs with the folder as its working directory. Private files are
mode 0600, folders 0700. ``DIR/site.json`` (public) says what was planned; over TLS a CA made
here is kept in ``DIR/ca/`` (its key belongs to the operator, in no party's folder).

Both phases of ``lcdm up`` are planned: the router serves the training run and its
evaluation run ``<run>-eval`` (one ACL holding every role under both), and the DSO, each agent,
the recorder and the view also get ``start-eval.sh`` and ``lcdm-<party>-eval.service``, which
run the evaluation on the held-out test days from the folder's training checkpoints, its
files under ``eval/`` as ``lcdm up`` lays them out (``eval/private/``, ``eval/logs/``,
``eval/agent_eval/``, the DSO's ``eval/dso_results.jsonl``). The view is the read-only role of
``lcdm view``: its folder holds its credentials and its command (the run, the network's name,
the agents' ids), no agent's allowance and nothing private of anyone else.

Over tcp the router's dictionary holds every process's password (that is how Zenoh checks
one); over TLS nothing of one party is in another's folder: the router holds only the CA's
certificate and its own key.
"""

from __future__ import annotations

import json
import os
import secrets
import shlex
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

from bus_schema.files import atomic_write_text
from deploy.bus import acl, tls
from deploy.bus.router import (
    ROUTER,
    Transport,
    client_config,
    endpoint_host,
    router_config,
    router_hosts,
)
from deploy.run.layout import Phase
from deploy.run.private_files import private_configs, write_private
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers
from dso_service.days import eval_episodes
from dso_service.profiles import load_profiles

PLAN_FILE = "site.json"
CA_DIR = "ca"
START = "start.sh"
START_EVAL = "start-eval.sh"
EVAL = Phase(Path("."), "eval")
"""Where the evaluation phase's files go in a party's folder (as under ``lcdm up``'s run)."""
VIEW_PORT = 8765
INSTALL_DIR = "/opt/lcdm"
PYTHON = "/usr/bin/python3"
RECORDING = "bus.mcap"
"""The recorder writes it in its folder; the replay plays the one copied into its own."""

Role = Literal["router", "dso", "agent", "recorder", "replay", "view"]


class Party(BaseModel):
    """One party of the plan: its folder (its name) and the commands that start it there."""

    name: str
    role: Role
    argv: list[str] = Field(description="run from the party's folder (the training phase)")
    eval_argv: list[str] | None = Field(
        None, description="the evaluation phase's command (the router serves both phases)"
    )


class SitePlan(BaseModel):
    """What ``lcdm sites plan`` wrote (``DIR/site.json``): read back by ``lcdm sites check``."""

    scenario: str
    algo: str
    run: str
    replay_run: str
    eval_run: str
    episodes: int
    n_envs: int
    eval_episodes: int
    eval_n_envs: int
    seed: int
    transport: Transport
    router: str = Field(description="the endpoint every client connects to")
    listen: str = Field(description="the endpoint the router listens on, on its machine")
    install_dir: str
    parties: list[Party]


def _write(path: Path, text: str, mode: int = 0o600) -> None:
    atomic_write_text(path, text, mode=mode)


def _folder(bundle: Path, name: str) -> Path:
    folder = bundle / name
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    return folder


def _identity(ca: tls.Authority, folder: Path, name: str, hosts: list[str]) -> tls.Identity:
    """``folder/tls/<name>.key|.pem`` and ``ca.pem``; the identity by paths relative to it."""
    (folder / "tls").mkdir(mode=0o700, exist_ok=True)
    tls.write_identity(ca, name, folder / "tls", hosts)
    return tls.Identity(
        Path("tls") / f"{name}.key", Path("tls") / f"{name}.pem", Path("tls/ca.pem")
    )


def start_script(party: Party, run: str, argv: list[str]) -> str:
    """``start.sh`` (or ``start-eval.sh``): the party's command ``argv``, from its own folder;
    arguments given to the script are added (e.g. ``--port 0`` to the view)."""
    return (
        "#!/bin/sh\n"
        f"# lcdm {party.name} of run {run}: starts it from this folder\n"
        f'cd "$(dirname "$0")" && exec {shlex.join(argv)} "$@"\n'
    )


def unit_name(party: str, phase: Literal["train", "eval"] = "train") -> str:
    return f"lcdm-{party}{'-eval' if phase == 'eval' else ''}.service"


def systemd_unit(party: Party, plan: SitePlan, phase: Literal["train", "eval"] = "train") -> str:
    """A systemd service running the party's command of ``phase`` from
    ``<install_dir>/<party>`` as user ``lcdm``, restarted on failure (a process resumes from
    its checkpoint), SIGTERM to stop (every process closes its session and exits 0 on it),
    writing only its own folder. The evaluation's unit stops the training's (Conflicts)."""
    folder = f"{plan.install_dir}/{party.name}"
    after = "network-online.target" + ("" if party.role == "router" else " lcdm-router.service")
    argv = party.argv if phase == "train" else party.eval_argv
    assert argv is not None, f"{party.name}: no command for the {phase} phase"
    run = plan.run if phase == "train" else plan.eval_run
    conflicts = f"\nConflicts={unit_name(party.name)}" if phase == "eval" else ""
    return f"""[Unit]
Description=lcdm {party.name} ({party.role}) of run {run}
Wants=network-online.target
After={after}{conflicts}

[Service]
Type=exec
User=lcdm
Group=lcdm
WorkingDirectory={folder}
ExecStart={shlex.join(argv)}
KillSignal=SIGTERM
TimeoutStopSec=30
Restart=on-failure
RestartSec=2
UMask=0077
NoNewPrivileges=yes
PrivateTmp=yes
ProtectSystem=strict
ProtectHome=yes
ReadWritePaths={folder}

[Install]
WantedBy=multi-user.target
"""


def _argv(
    role: Role, name: str, python: str, plan: SitePlan, network: str, agents: list[str]
) -> tuple[list[str], list[str] | None]:
    """The party's commands of the training phase and of the evaluation phase (None: none)."""
    match role:
        case "router":
            return [python, "-m", "deploy.bus.router", "--config", "router.json5"], None
        case "dso" | "agent":
            module = "dso_service" if role == "dso" else "load_agent"
            train = [python, "-m", module, "--config", f"private/{name}.json"]
            return train, [*train[:-1], str(EVAL.private / f"{name}.json")]
        case "recorder":

            def record(run: str, out: Path, logs: Path) -> list[str]:
                return [
                    python, "-m", "deploy.recording.recorder", "--zenoh-config",
                    "zenoh/recorder.json5", "--run", run, "--out", str(out), "--scenario",
                    Path(plan.scenario).stem, "--algo", plan.algo, "--log",
                    str(logs / "recorder.jsonl"),
                ]  # fmt: skip

            return (
                record(plan.run, Path(RECORDING), Path("logs")),
                record(plan.eval_run, EVAL.dir / RECORDING, EVAL.logs),
            )
        case "replay":
            return [
                python, "-m", "deploy.cli", "replay", RECORDING, "--run", plan.replay_run,
                "--connect", plan.router, "--run-dir", ".",
            ], None  # fmt: skip
        case "view":

            def view(run: str) -> list[str]:
                return [
                    python, "-m", "deploy.cli", "view", "--zenoh-config", "zenoh/view.json5",
                    "--run", run, "--network", network, "--agents", *agents,
                    "--port", str(VIEW_PORT),
                ]  # fmt: skip

            return view(plan.run), view(plan.eval_run)


def bundle_policy(plan: SitePlan) -> dict:
    """The router's ACL of a bundle: every role under the training run and the evaluation
    run, the replay's under the replay run; subjects by user name (tcp) or certificate (tls)."""
    scn = load_scenario(plan.scenario)
    by: acl.Identified = "cert_common_names" if plan.transport == "tls" else "usernames"
    procs_of = speakers(scn.agent_ids, plan.algo)
    return acl.access_control(
        procs_of, scn.edges, plan.run, plan.replay_run, by, more_runs=[plan.eval_run]
    )


def plan_sites(
    spec: RunSpec,
    router: str,
    out: Path,
    listen: str | None = None,
    ca_dir: Path | None = None,
    python: str = PYTHON,
    install_dir: str = INSTALL_DIR,
    eval_n_envs: int = 0,
) -> SitePlan:
    """Write the bundle of ``spec``'s training and evaluation into ``out`` (which must not
    hold one yet).

    ``router`` is the endpoint clients connect to (``tcp/HOST:PORT`` or ``tls/HOST:PORT``:
    the transport; over TLS HOST goes into the router's certificate); the router listens on
    ``listen`` (default: that port on every address). Over TLS the certificates are issued by
    the CA in ``ca_dir`` (``ca.pem``, ``ca.key``) or by one made here into ``out/ca/``. The
    evaluation covers every test day with ``eval_n_envs`` days per episode (0: all at once).
    The view gets a folder only when the network is a built-in one (its diagram is drawn from
    the network, which a feeder of one's own would bring only in the DSO's private config)."""
    endpoint_host(router)  # ValueError naming the endpoint
    transport_name, _, _ = router.partition("/")
    if transport_name not in ("tcp", "tls"):
        raise ValueError(f"--router {router!r}: the transport must be tcp or tls")
    transport: Transport = "tls" if transport_name == "tls" else "tcp"
    listen = listen or f"{transport}/0.0.0.0:{router.rsplit(':', 1)[1]}"
    if not listen.startswith(f"{transport}/"):
        raise ValueError(f"--listen {listen!r}: must use the transport of --router ({transport})")
    endpoint_host(listen)
    n_test = len(load_profiles().test_days)
    if not 0 <= eval_n_envs <= n_test:
        raise ValueError(f"--eval-envs {eval_n_envs}: must be 0 (all) to {n_test}, the test days")
    eval_n_envs = eval_n_envs or n_test
    out = Path(out)
    if (out / PLAN_FILE).exists():
        raise ValueError(f"--out {out}: already holds a bundle ({PLAN_FILE}); use a new folder")
    scn = load_scenario(spec.scenario)
    procs_of = speakers(scn.agent_ids, spec.algo)
    roles: dict[str, Role] = {
        ROUTER: "router",
        acl.DSO: "dso",
        **{p: "agent" for p in procs_of},
        acl.RECORDER: "recorder",
        acl.REPLAY: "replay",
        **({acl.VIEW: "view"} if isinstance(scn.network, str) else {}),
    }
    plan = SitePlan(
        scenario=spec.scenario, algo=spec.algo, run=spec.run, replay_run=f"{spec.run}-replay",
        eval_run=f"{spec.run}-eval", episodes=spec.episodes, n_envs=spec.n_envs,
        eval_episodes=eval_episodes(eval_n_envs), eval_n_envs=eval_n_envs, seed=spec.seed,
        transport=transport, router=router, listen=listen, install_dir=install_dir, parties=[],
    )  # fmt: skip
    for n, r in roles.items():
        argv, eval_argv = _argv(r, n, python, plan, str(scn.network), scn.agent_ids)
        plan.parties.append(Party(name=n, role=r, argv=argv, eval_argv=eval_argv))
    policy = bundle_policy(plan)
    out.mkdir(parents=True, exist_ok=True)
    folders = {p.name: _folder(out, p.name) for p in plan.parties}

    clients = [p.name for p in plan.parties if p.role != "router"]
    if transport == "tls":
        tls.require_cryptography()
        if ca_dir is None:
            ca = tls.new_authority()
            (out / CA_DIR).mkdir(mode=0o700, exist_ok=True)
            tls.write_authority(ca, out / CA_DIR)
        else:
            ca = tls.load_authority(ca_dir)
        for name in clients:
            identity = _identity(ca, folders[name], name, [])
            cfg = client_config(name, None, router, identity)
            _write(folders[name] / "zenoh" / f"{name}.json5", json.dumps(cfg, indent=2))
        identity = _identity(ca, folders[ROUTER], ROUTER, router_hosts(router, listen))
        rcfg = router_config(listen, policy, identity=identity)
    else:
        passwords = {p: secrets.token_urlsafe(24) for p in [ROUTER, *clients]}
        for name in clients:
            cfg = client_config(name, passwords[name], router)
            _write(folders[name] / "zenoh" / f"{name}.json5", json.dumps(cfg, indent=2))
        dictionary = "".join(f"{p}:{passwords[p]}\n" for p in clients)
        _write(folders[ROUTER] / "credentials.txt", dictionary)
        rcfg = router_config(listen, policy, Path("credentials.txt"), passwords[ROUTER])
    _write(folders[ROUTER] / "router.json5", json.dumps(rcfg, indent=2))

    phases = [
        (Phase(Path("."), "train"), spec.episodes, spec.n_envs, plan.run),
        (EVAL, plan.eval_episodes, plan.eval_n_envs, plan.eval_run),
    ]
    for phase, episodes, n_envs, run in phases:
        configs = private_configs(spec, scn, phase, episodes, n_envs, run, zenoh_dir=Path("zenoh"))
        for name, config in configs.items():
            for d in (phase.private, phase.logs):
                (folders[name] / d).mkdir(mode=0o700, parents=True, exist_ok=True)
            write_private(folders[name] / phase.private / f"{name}.json", config)
    for party in plan.parties:
        folder = folders[party.name]
        for sub in ("logs", "metrics"):
            (folder / sub).mkdir(mode=0o700, exist_ok=True)
        _write(folder / START, start_script(party, plan.run, party.argv), mode=0o700)
        _write(folder / unit_name(party.name), systemd_unit(party, plan), mode=0o644)
        if party.role == "recorder":
            (folder / EVAL.logs).mkdir(mode=0o700, parents=True, exist_ok=True)
        if party.eval_argv is not None:
            script = start_script(party, plan.eval_run, party.eval_argv)
            _write(folder / START_EVAL, script, mode=0o700)
            unit = systemd_unit(party, plan, "eval")
            _write(folder / unit_name(party.name, "eval"), unit, mode=0o644)
    _write(out / PLAN_FILE, plan.model_dump_json(indent=1), mode=0o644)
    return plan


def renew(bundle: Path, party: str, ca_dir: Path | None = None) -> tls.Identity:
    """A fresh key and certificate for ``party`` of the bundle (same common name, so the ACL
    is unchanged; the router's naming the same hosts), issued by the CA in ``ca_dir``
    (default ``bundle/ca``): copy its folder's ``tls/`` to its machine and restart it."""
    plan = SitePlan.model_validate_json((Path(bundle) / PLAN_FILE).read_text())
    if plan.transport != "tls":
        raise ValueError(f"{bundle / PLAN_FILE}: a tcp bundle has no certificates")
    if party not in {p.name for p in plan.parties}:
        raise ValueError(f"party {party!r}: not in {bundle / PLAN_FILE}")
    ca = tls.load_authority(ca_dir or Path(bundle) / CA_DIR)
    folder = Path(bundle) / party
    hosts = router_hosts(plan.router, plan.listen) if party == ROUTER else []
    return _identity(ca, folder, party, hosts)
