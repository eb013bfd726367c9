"""The embedded Zenoh router: credentials, client configs, and the router process itself.

``write_router_files`` generates, under ``<run_dir>/zenoh/`` (directory mode 0700, files 0600):

- ``credentials.txt`` (``--transport tcp``): the router's user/password dictionary
  (``user:password`` per line);
- ``tls/`` (``--transport tls``): a CA made for the run (its key is not kept), and one key and
  certificate per process with its name as common name (``deploy.bus.tls``), the router's too;
- ``router.json5``: the router's own config (listen endpoint, no scouting, auth, ACL);
- ``<process>.json5``: one client config per process (``dso``, ``agent-<id>``, ``recorder``,
  ``view``),
  client mode, connecting only to the router, multicast and gossip scouting off, and the
  process's own user and password, or its own key and certificate (mutual TLS).

The router is a Python Zenoh session in router mode (``serve``), run as its own OS process by
``start_router_process`` (``python -m deploy.bus.router --config <run_dir>/zenoh/router.json5``).

Without a given port the router binds port 0 itself (no port picked first and bound later, which
two runs starting at once could both pick): once it listens, it writes the port the OS gave it
into ``router.json5`` (a restart binds the same one) and into each client config, then
``router.serving.json`` (its pid and endpoint), which its starter waits for.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, Field

from bus_schema import children, keys
from deploy.bus import acl, tls
from deploy.scenario import processes

LOCALHOST = "127.0.0.1"
ROUTER = "router"
"""The router's own Zenoh user name and certificate common name."""
Transport = Literal["tcp", "tls"]
"""tcp: user/password authentication, payloads in clear; tls: every link mutual TLS, each
process known by its certificate's common name, no passwords."""
WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::")


class RouterFiles(BaseModel):
    """Where ``write_router_files`` put everything, and the endpoint clients connect to (with
    port 0 until the router serves: ``wait_until_serving`` returns the bound one)."""

    endpoint: str
    listen: str
    router_config: Path
    credentials: Path | None = Field(description="the user/password dictionary (tcp only)")
    clients: dict[str, Path]


SERVING_FILE = "router.serving.json"


class Serving(BaseModel):
    """What a router process writes next to its config once it listens."""

    pid: int
    listen: str = Field(description="the endpoint it bound, its real port for a configured 0")


def _no_scouting() -> dict[str, Any]:
    """Multicast and gossip scouting off: a process only ever talks to the router it is given."""
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def tls_link(identity: tls.Identity, side: Literal["listen", "connect"]) -> dict[str, Any]:
    """The ``transport.link.tls`` section of a process holding ``identity``: mutual TLS (the
    router asks every client for a certificate from the CA, each client checks the router's
    against the host it connects to), and a link whose certificate expires is closed."""
    return {
        "root_ca_certificate": str(identity.root),
        f"{side}_private_key": str(identity.key),
        f"{side}_certificate": str(identity.certificate),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


TLS_FILES = ("root_ca_certificate", "connect_private_key", "connect_certificate",
             "listen_private_key", "listen_certificate")  # fmt: skip
"""The fields of ``transport.link.tls`` that name files."""


def config_transport(cfg: Mapping[str, Any]) -> Transport:
    """The transport a Zenoh config of ours is for: tls if it has a TLS link section."""
    return "tls" if "tls" in cfg.get("transport", {}).get("link", {}) else "tcp"


def rooted(cfg: Mapping[str, Any], base: Path) -> dict[str, Any]:
    """``cfg`` (a copy) with the TLS files it names made absolute against ``base``: a sites
    bundle's configs name them relative to the party's folder (its working directory), so a
    config opened from elsewhere (``lcdm sites check``, ``lcdm replay --run-dir``) needs it."""
    out = json.loads(json.dumps(cfg))
    link = out.get("transport", {}).get("link", {}).get("tls", {})
    for field in TLS_FILES:
        if field in link:
            link[field] = str((Path(base) / link[field]).resolve())
    return out


SHARED_MEMORY_OFF = {"enabled": False}
"""Zenoh's shared memory, off on every link of every process. Zenoh 1.10 moves a payload over
3 KiB between processes of one machine through /dev/shm (on by default), and a receiver drops
such a sample silently, reliable or not, when it cannot map it in time: a receiving thread
descheduled past the sender's 100 ms watchdog (eclipse-zenoh/zenoh#2628) or a segment it
cannot attach (#2788). Measured here: in one suite run of seven at load 4-8 none of agent-22's
twenty re-puts of its 68 kB critic reached either neighbour, while theirs reached it; over TLS
and between machines the payload would bypass the link (tests/test_netns_tls.py saw every
critic after the first vanish from the wire). What it bought: 4 ms of an hour's round trip
(12.3 against 7.9 ms), nothing measurable in training (over tcp without it against with it,
median ratio 1.003 over 12 paired repeats, docs/experiments.md#tls)."""


def client_config(
    user: str,
    password: str | None,
    connect: str,
    identity: tls.Identity | None = None,
) -> dict[str, Any]:
    """Config of one client process: authenticated by ``password`` or, over TLS, by
    ``identity``; with neither, no authentication at all. Every payload goes over the link
    (``SHARED_MEMORY_OFF``)."""
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "listen": {"endpoints": []},
        "scouting": _no_scouting(),
        "transport": {"shared_memory": dict(SHARED_MEMORY_OFF)},
    }
    if password is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    if identity is not None:
        cfg["transport"]["link"] = {"tls": tls_link(identity, "connect")}
    return cfg


BLOCKED_CLOSE_US = 1_000_000
"""How long (microseconds) the router may block forwarding a reliable (BLOCK) message to one
client before it closes that client's session (Zenoh's default: 5 s). Every publisher here uses
BLOCK, and the router forwards a message to its subscribers in turn: a client that stops
reading (its link cut, its process stopped) fills its queue, and the next Signal or critic for
it held up everyone else's copy until the close. With the 5 s default a netns cut of one agent
stalled the others past a 3 s bid deadline (every agent late, three void episodes, the DSO
gave up); 1 s keeps that stall under any deadline here. A healthy client's Zenoh threads drain
its socket apart from Python, so only a stopped or cut one is closed (it rejoins later)."""


def router_config(
    listen: str,
    access_control: Mapping[str, Any],
    dictionary_file: Path | None = None,
    password: str | None = None,
    identity: tls.Identity | None = None,
) -> dict[str, Any]:
    """Config of the router: listens on ``listen`` only, no scouting, user/password auth
    (``dictionary_file``, its own ``password``) or mutual TLS (``identity``: only ``tls``
    links accepted), the ACL, no shared memory, and a client it cannot write to for
    ``BLOCKED_CLOSE_US`` is dropped. Its admin space is on, read-only, for ``serve`` to learn
    the port it bound (the ACL keeps clients out of it)."""
    link: dict[str, Any] = {
        "tx": {"queue": {"congestion_control": {"block": {"wait_before_close": BLOCKED_CLOSE_US}}}}
    }
    transport: dict[str, Any] = {"link": link, "shared_memory": dict(SHARED_MEMORY_OFF)}
    if dictionary_file is not None:
        transport["auth"] = {
            "usrpwd": {
                "user": ROUTER,
                "password": password,
                "dictionary_file": str(dictionary_file),
            }
        }
    if identity is not None:
        link["protocols"] = ["tls"]
        link["tls"] = tls_link(identity, "listen")
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": []},
        "scouting": _no_scouting(),
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
        "transport": transport,
        "access_control": dict(access_control),
    }


def endpoint_host(endpoint: str) -> str:
    """The host of ``<proto>/<host>:<port>`` (an IPv6 address without its brackets)."""
    _, sep, address = endpoint.partition("/")
    host, colon, port = address.rpartition(":")
    if not sep or not colon or not host or not port.isdigit():
        raise ValueError(f"endpoint {endpoint!r}: expected tcp/HOST:PORT or tls/HOST:PORT")
    return host.removeprefix("[").removesuffix("]")


def router_hosts(*endpoints: str) -> list[str]:
    """The hosts a router certificate names: those of ``endpoints`` that are not wildcards."""
    hosts = sorted({h for e in endpoints if (h := endpoint_host(e)) not in WILDCARD_HOSTS})
    if not hosts:
        raise ValueError(f"router endpoints {list(endpoints)}: no host for its certificate")
    return hosts


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 0600 (temp file + rename, never world-readable)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)
    os.replace(tmp, path)


def write_router_files(
    run_dir: Path,
    speakers: Mapping[str, Sequence[str]],
    edges: Sequence[tuple[str, str]],
    run: str = keys.ANY_RUN,
    port: int | None = None,
    connect: str | None = None,
    host: str = LOCALHOST,
    replay_run: str | None = None,
    transport: Transport = "tcp",
    authority: tls.Authority | None = None,
) -> RouterFiles:
    """Generate fresh credentials, the router config and one client config per process.

    The router listens on ``<transport>/<host>:<port>`` (the OS's pick if ``port`` is None;
    ``host`` ``0.0.0.0`` to serve other machines); clients connect there, or to ``connect``
    (e.g. ``tls/HOST:PORT`` as seen from the clients' machine; its host goes into the router's
    certificate). Processes: ``dso``, ``recorder``, ``view``, every key of ``speakers`` and, if
    ``replay_run`` is given, ``replay`` (see ``deploy.bus.acl``). Over TLS the certificates
    are issued by ``authority``, by default a CA made here whose key is then forgotten.
    """
    by: acl.Identified = "cert_common_names" if transport == "tls" else "usernames"
    policy = acl.access_control(speakers, edges, run, replay_run, by)
    listen = f"{transport}/{host}:{port if port is not None else 0}"
    endpoint = connect or listen
    zdir = Path(run_dir) / "zenoh"
    zdir.mkdir(parents=True, exist_ok=True)
    os.chmod(zdir, 0o700)

    processes = [acl.DSO, acl.RECORDER, acl.VIEW, *speakers, *([acl.REPLAY] if replay_run else [])]
    router_path = zdir / "router.json5"
    clients = {p: zdir / f"{p}.json5" for p in processes}
    credentials: Path | None = None
    if transport == "tls":
        tls.require_cryptography()
        ca = authority or tls.new_authority()
        tdir = (zdir / "tls").resolve()
        tdir.mkdir(mode=0o700, exist_ok=True)
        hosts = router_hosts(listen, endpoint)
        for p in processes:
            cfg = client_config(p, None, endpoint, tls.write_identity(ca, p, tdir))
            _write_private(clients[p], json.dumps(cfg, indent=2))
        cfg = router_config(listen, policy, identity=tls.write_identity(ca, ROUTER, tdir, hosts))
    else:
        passwords = {p: secrets.token_urlsafe(24) for p in [ROUTER, *processes]}
        credentials = zdir / "credentials.txt"
        _write_private(credentials, "".join(f"{p}:{passwords[p]}\n" for p in processes))
        for p in processes:
            cfg = client_config(p, passwords[p], endpoint)
            _write_private(clients[p], json.dumps(cfg, indent=2))
        cfg = router_config(listen, policy, credentials.resolve(), passwords[ROUTER])
    _write_private(router_path, json.dumps(cfg, indent=2))
    return RouterFiles(
        endpoint=endpoint,
        listen=listen,
        router_config=router_path,
        credentials=credentials,
        clients=clients,
    )


def _bound(session: zenoh.Session, listen: str) -> str:
    """``listen`` with the port the router bound (the OS's for port 0), from its admin space
    (every locator it lists carries that port; clients cannot query it: the ACL denies)."""
    head, port = listen.rsplit(":", 1)
    if port != "0":
        return listen
    for reply in session.get(f"@/{session.info.zid()}/router", timeout=10.0):
        if reply.ok is not None:
            locators = json.loads(reply.ok.payload.to_string())["locators"]
            return f"{head}:{locators[0].rsplit(':', 1)[1]}"
    raise RuntimeError("router: its admin space did not answer with its locators")


def _repoint(zdir: Path, placeholder: str, bound: str) -> None:
    """Rewrite every config in ``zdir`` that listens or connects on ``placeholder``."""
    for path in zdir.glob("*.json5"):
        cfg = json.loads(path.read_text())
        for side in ("listen", "connect"):
            cfg[side]["endpoints"] = [
                bound if e == placeholder else e for e in cfg[side]["endpoints"]
            ]
        _write_private(path, json.dumps(cfg, indent=2))


def serve(config_path: Path) -> None:
    """Run the router session from ``config_path`` until SIGTERM or SIGINT, then close it.

    Once it listens: a configured port 0 is replaced by the bound port in every config beside
    ``config_path``, then ``SERVING_FILE`` says where it listens."""
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    configured = json.loads(config_path.read_text())["listen"]["endpoints"][0]
    # Zenoh logs on stdout: there, with the router's own lines, a refused client (its
    # certificate, say) is a warning in the launcher's logs/router.stderr
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    zenoh.init_log_from_env_or("warn")
    try:
        with zenoh.open(zenoh.Config.from_file(str(config_path))) as session:
            listen = _bound(session, configured)
            if listen != configured:
                _repoint(config_path.parent, configured, listen)
            serving = Serving(pid=os.getpid(), listen=listen)
            _write_private(config_path.parent / SERVING_FILE, serving.model_dump_json())
            print(
                f"router listening on {listen}; client configs in {config_path.parent}",
                file=sys.stderr,
                flush=True,
            )
            while not stop.wait(1.0):
                pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def run_router(
    agent_ids: list[str],
    edges: list[tuple[str, str]],
    port: int | None,
    run_dir: Path,
    speakers: Mapping[str, Sequence[str]] | None = None,
    run: str = keys.ANY_RUN,
    connect: str | None = None,
    host: str = LOCALHOST,
    replay_run: str | None = None,
    transport: Transport = "tcp",
) -> None:
    """``lcdm router``: write the client configs under ``run_dir/zenoh`` and serve until
    SIGTERM/SIGINT (it says where it listens on stderr). See ``write_router_files`` for the
    other arguments."""
    files = write_router_files(
        run_dir,
        speakers or processes.speakers(agent_ids),
        edges,
        run,
        port,
        connect,
        host,
        replay_run,
        transport,
    )
    serve(files.router_config)


def router_argv(config_path: Path) -> list[str]:
    """The command line of the router process serving ``config_path``."""
    return [sys.executable, "-m", "deploy.bus.router", "--config", str(config_path)]


def wait_until_serving(proc: subprocess.Popen, files: RouterFiles, timeout_s: float) -> str:
    """Wait until the router process ``proc`` listens (its own ``SERVING_FILE``, not whoever
    answers on the port); the endpoint clients connect to. Kill it if it never does."""
    path = files.router_config.parent / SERVING_FILE
    deadline = time.monotonic() + timeout_s
    while True:
        if path.exists():
            serving = Serving.model_validate_json(path.read_text())
            if serving.pid == proc.pid:  # clients given another endpoint (``connect``) keep it
                return serving.listen if files.endpoint == files.listen else files.endpoint
        if proc.poll() is not None:
            raise RuntimeError(
                f"router exited with code {proc.returncode} before listening on {files.listen}"
            )
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise TimeoutError(f"router not listening on {files.listen} after {timeout_s} s")
        time.sleep(0.05)


def start_router_process(
    agent_ids: list[str],
    edges: list[tuple[str, str]],
    run_dir: Path,
    port: int | None = None,
    speakers: Mapping[str, Sequence[str]] | None = None,
    run: str = keys.ANY_RUN,
    connect: str | None = None,
    host: str = LOCALHOST,
    timeout_s: float = 20.0,
    replay_run: str | None = None,
    transport: Transport = "tcp",
) -> tuple[subprocess.Popen, str]:
    """Write the router files, spawn the router as its own OS process, wait until it listens.

    Returns the process and the endpoint the clients connect to. Stop it with ``terminate()``
    (SIGTERM: the router closes its session and exits 0).
    """
    files = write_router_files(
        run_dir,
        speakers or processes.speakers(agent_ids),
        edges,
        run,
        port,
        connect,
        host,
        replay_run,
        transport,
    )
    proc = children.spawn(router_argv(files.router_config))
    return proc, wait_until_serving(proc, files, timeout_s)


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m deploy.bus.router --config FILE``: serve a router config written beforehand."""
    parser = argparse.ArgumentParser(prog="python -m deploy.bus.router", description=main.__doc__)
    parser.add_argument("--config", type=Path, required=True, help="router.json5 to serve")
    serve(parser.parse_args(argv).config)


if __name__ == "__main__":
    main()
