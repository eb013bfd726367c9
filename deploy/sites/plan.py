"""``lcdm sites plan``: one folder per party of a deployment across machines.

Each party (the router, the DSO, each agent process, the recorder, the replay) gets a folder
holding its Zenoh config, its private config (the DSO's and each agent's share of the
scenario), only its own credentials (a password, or over TLS its key and certificate and the
CA's certificate), the one command that starts it there (``start.sh``, run from the folder)
and a systemd unit doing the same from ``<install-dir>/<party>``. Every path in a folder is
relative to it: the process runs with the folder as its working directory. Private files are
mode 0600, folders 0700. ``DIR/site.json`` (public) says what was planned; over TLS a CA made
here is kept in ``DIR/ca/`` (its key belongs to the operator, in no party's folder).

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

PLAN_FILE = "site.json"
CA_DIR = "ca"
START = "start.sh"
INSTALL_DIR = "/opt/lcdm"
PYTHON = "/usr/bin/python3"
RECORDING = "bus.mcap"
"""The recorder writes it in its folder; the replay plays the one copied into its own."""

Role = Literal["router", "dso", "agent", "recorder", "replay"]


class Party(BaseModel):
    """One party of the plan: its folder (its name) and the command that starts it there."""

    name: str
    role: Role
    argv: list[str] = Field(description="run from the party's folder")


class SitePlan(BaseModel):
    """What ``lcdm sites plan`` wrote (``DIR/site.json``): read back by ``lcdm sites check``."""

    scenario: str
    algo: str
    run: str
    replay_run: str
    episodes: int
    n_envs: int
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


def start_script(party: Party, run: str) -> str:
    """``start.sh``: the party's command, from its own folder."""
    return (
        "#!/bin/sh\n"
        f"# lcdm {party.name} of run {run}: starts it from this folder\n"
        f'cd "$(dirname "$0")" && exec {shlex.join(party.argv)}\n'
    )


def systemd_unit(party: Party, plan: SitePlan) -> str:
    """A systemd service running the party from ``<install_dir>/<party>`` as user ``lcdm``,
    restarted on failure (a process resumes from its checkpoint), SIGTERM to stop (every
    process closes its session and exits 0 on it), writing only its own folder."""
    folder = f"{plan.install_dir}/{party.name}"
    after = "network-online.target" + ("" if party.role == "router" else " lcdm-router.service")
    return f"""[Unit]
Description=lcdm {party.name} ({party.role}) of run {plan.run}
Wants=network-online.target
After={after}

[Service]
Type=exec
User=lcdm
Group=lcdm
WorkingDirectory={folder}
ExecStart={shlex.join(party.argv)}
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
    role: Role, name: str, python: str, run: str, replay_run: str, router: str, spec: RunSpec
) -> list[str]:
    match role:
        case "router":
            return [python, "-m", "deploy.bus.router", "--config", "router.json5"]
        case "dso":
            return [python, "-m", "dso_service", "--config", "private/dso.json"]
        case "agent":
            return [python, "-m", "load_agent", "--config", f"private/{name}.json"]
        case "recorder":
            return [
                python, "-m", "deploy.recording.recorder", "--zenoh-config",
                "zenoh/recorder.json5", "--run", run, "--out", RECORDING, "--scenario",
                Path(spec.scenario).stem, "--algo", spec.algo, "--log", "logs/recorder.jsonl",
            ]  # fmt: skip
        case "replay":
            return [
                python, "-m", "deploy.cli", "replay", RECORDING, "--run", replay_run,
                "--connect", router, "--run-dir", ".",
            ]  # fmt: skip


def plan_sites(
    spec: RunSpec,
    router: str,
    out: Path,
    listen: str | None = None,
    ca_dir: Path | None = None,
    python: str = PYTHON,
    install_dir: str = INSTALL_DIR,
) -> SitePlan:
    """Write the bundle of ``spec``'s training into ``out`` (which must not hold one yet).

    ``router`` is the endpoint clients connect to (``tcp/HOST:PORT`` or ``tls/HOST:PORT``:
    the transport; over TLS HOST goes into the router's certificate); the router listens on
    ``listen`` (default: that port on every address). Over TLS the certificates are issued by
    the CA in ``ca_dir`` (``ca.pem``, ``ca.key``) or by one made here into ``out/ca/``."""
    endpoint_host(router)  # ValueError naming the endpoint
    transport_name, _, _ = router.partition("/")
    if transport_name not in ("tcp", "tls"):
        raise ValueError(f"--router {router!r}: the transport must be tcp or tls")
    transport: Transport = "tls" if transport_name == "tls" else "tcp"
    listen = listen or f"{transport}/0.0.0.0:{router.rsplit(':', 1)[1]}"
    if not listen.startswith(f"{transport}/"):
        raise ValueError(f"--listen {listen!r}: must use the transport of --router ({transport})")
    endpoint_host(listen)
    out = Path(out)
    if (out / PLAN_FILE).exists():
        raise ValueError(f"--out {out}: already holds a bundle ({PLAN_FILE}); use a new folder")
    scn = load_scenario(spec.scenario)
    procs_of = speakers(scn.agent_ids, spec.algo)
    replay_run = f"{spec.run}-replay"
    roles: dict[str, Role] = {
        ROUTER: "router",
        acl.DSO: "dso",
        **{p: "agent" for p in procs_of},
        acl.RECORDER: "recorder",
        acl.REPLAY: "replay",
    }
    parties = [
        Party(name=n, role=r, argv=_argv(r, n, python, spec.run, replay_run, router, spec))
        for n, r in roles.items()
    ]
    plan = SitePlan(
        scenario=spec.scenario, algo=spec.algo, run=spec.run, replay_run=replay_run,
        episodes=spec.episodes, n_envs=spec.n_envs, seed=spec.seed, transport=transport,
        router=router, listen=listen, install_dir=install_dir, parties=parties,
    )  # fmt: skip
    by: acl.Identified = "cert_common_names" if transport == "tls" else "usernames"
    policy = acl.access_control(procs_of, scn.edges, spec.run, replay_run, by)
    out.mkdir(parents=True, exist_ok=True)
    folders = {p.name: _folder(out, p.name) for p in parties}

    clients = [p.name for p in parties if p.role != "router"]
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
            cfg = client_config(name, passwords[name], router, shared_memory=False)
            _write(folders[name] / "zenoh" / f"{name}.json5", json.dumps(cfg, indent=2))
        dictionary = "".join(f"{p}:{passwords[p]}\n" for p in clients)
        _write(folders[ROUTER] / "credentials.txt", dictionary)
        rcfg = router_config(
            listen, policy, Path("credentials.txt"), passwords[ROUTER], shared_memory=False
        )
    _write(folders[ROUTER] / "router.json5", json.dumps(rcfg, indent=2))

    configs = private_configs(
        spec, scn, Phase(Path("."), "train"), spec.episodes, spec.n_envs, spec.run
    )
    for name, config in configs.items():
        (folders[name] / "private").mkdir(mode=0o700, exist_ok=True)
        write_private(folders[name] / "private" / f"{name}.json", config)
    for party in parties:
        folder = folders[party.name]
        for sub in ("logs", "metrics"):
            (folder / sub).mkdir(mode=0o700, exist_ok=True)
        _write(folder / START, start_script(party, spec.run), mode=0o700)
        _write(folder / f"lcdm-{party.name}.service", systemd_unit(party, plan), mode=0o644)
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
