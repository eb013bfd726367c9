"""``lcdm sites check DIR``: is a bundle of ``lcdm sites plan`` fit to deploy?

Every finding names the file and the reason: a party's folder or file missing or readable by
others; a client config that does not connect to the planned router endpoint over the
planned transport; over TLS a key that is not its certificate's, a certificate not signed by
the CA the router trusts, not named for its party, expired, or (the router's) not naming the
host clients reach it by; over tcp a password the router's dictionary does not hold; a DSO's
or agent's private config of either phase missing or for another run; a router ACL other than
the one the scenario gives; and (unless offline) a router endpoint nothing answers on.
"""

from __future__ import annotations

import json
import stat
from pathlib import Path

from pydantic import ValidationError

from deploy.bus import acl, tls
from deploy.bus.router import ROUTER, endpoint_host, rooted
from deploy.run.layout import Phase
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers
from deploy.sites.plan import EVAL, PLAN_FILE, SitePlan, bundle_policy


def _json(path: Path, errors: list[str]) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        errors.append(f"{path}: missing")
    except (OSError, json.JSONDecodeError) as err:
        errors.append(f"{path}: not readable JSON ({err})")
    return None


SECRET_FILES = (
    "zenoh/*",
    "tls/*.key",
    "tls/*[!a].pem",
    "private/*",
    "eval/private/*",
    "*.json5",
    "*.txt",
)
"""The planned files only their party may read (what the processes write later, its logs and
checkpoints, is kept private by its unit's umask)."""


def _private(folder: Path, errors: list[str]) -> None:
    """The folder is 0700 and no secret file in it is readable by group or others."""
    if stat.S_IMODE(folder.stat().st_mode) != 0o700:
        errors.append(f"{folder}: mode {stat.S_IMODE(folder.stat().st_mode):o}, not 700")
    for path in sorted({p for pattern in SECRET_FILES for p in folder.glob(pattern)}):
        if path.is_file() and stat.S_IMODE(path.stat().st_mode) & 0o077:
            mode = stat.S_IMODE(path.stat().st_mode)
            errors.append(f"{path}: readable by others (mode {mode:o})")


def _reachable(bundle: Path, plan: SitePlan) -> str | None:
    """Why the recorder's session (it may publish nothing) cannot be opened through the
    planned router from here, None when it can: a real Zenoh login with its credentials."""
    import zenoh

    folder = bundle / acl.RECORDER
    cfg = rooted(json.loads((folder / "zenoh" / f"{acl.RECORDER}.json5").read_text()), folder)
    try:
        with zenoh.open(zenoh.Config.from_json5(json.dumps(cfg))):
            return None
    except zenoh.ZError as err:
        return f"router endpoint {plan.router}: the recorder's session could not open ({err})"


def check_sites(bundle: Path, offline: bool = False) -> list[str]:
    """Every reason the bundle in ``bundle`` would not deploy as planned (empty: it would)."""
    bundle = Path(bundle)
    errors: list[str] = []
    try:
        plan = SitePlan.model_validate_json((bundle / PLAN_FILE).read_text())
    except FileNotFoundError:
        return [f"{bundle / PLAN_FILE}: missing (not a bundle of lcdm sites plan)"]
    except ValidationError as err:
        return [f"{bundle / PLAN_FILE}: {err.errors()[0]['loc']}: {err.errors()[0]['msg']}"]
    scn = load_scenario(plan.scenario)
    procs_of = speakers(scn.agent_ids, plan.algo)
    expected = {ROUTER, acl.DSO, acl.RECORDER, acl.REPLAY, *procs_of}
    if isinstance(scn.network, str):
        expected.add(acl.VIEW)
    if missing := sorted(expected - {p.name for p in plan.parties}):
        errors.append(f"{bundle / PLAN_FILE}: the scenario's parties {missing} are not planned")
    roots: dict[str, bytes] = {}
    passwords: dict[str, str] = {}
    for party in plan.parties:
        folder = bundle / party.name
        if not folder.is_dir():
            errors.append(f"{folder}: missing (the folder of {party.name})")
            continue
        _private(folder, errors)
        if party.role == "router":
            continue
        if party.role in ("dso", "agent"):
            for phase, run in ((Phase(Path("."), "train"), plan.run), (EVAL, plan.eval_run)):
                private = folder / phase.private / f"{party.name}.json"
                if (cfg := _json(private, errors)) is not None and cfg.get("run") != run:
                    errors.append(f"{private}: run {cfg.get('run')!r}, not {run!r}")
        config = folder / "zenoh" / f"{party.name}.json5"
        cfg = _json(config, errors)
        if cfg is None:
            continue
        if cfg.get("connect", {}).get("endpoints") != [plan.router]:
            errors.append(f"{config}: connects to {cfg.get('connect')}, not [{plan.router!r}]")
        link = cfg.get("transport", {}).get("link", {}).get("tls")
        if plan.transport == "tls":
            if link is None:
                errors.append(f"{config}: no transport.link.tls section (the plan is TLS)")
                continue
            identity = tls.Identity(
                folder / link["connect_private_key"],
                folder / link["connect_certificate"],
                folder / link["root_ca_certificate"],
            )
            errors += tls.check_identity(identity, party.name)
            if identity.root.is_file():
                roots[party.name] = identity.root.read_bytes()
        else:
            usrpwd = cfg.get("transport", {}).get("auth", {}).get("usrpwd", {})
            if usrpwd.get("user") != party.name:
                errors.append(f"{config}: user {usrpwd.get('user')!r}, not {party.name!r}")
            passwords[party.name] = usrpwd.get("password", "")
    router_dir = bundle / ROUTER
    rcfg = _json(router_dir / "router.json5", errors) if router_dir.is_dir() else None
    if rcfg is not None:
        errors += _check_router(plan, router_dir, rcfg, roots, passwords)
    if not offline and not errors and (why := _reachable(bundle, plan)) is not None:
        errors.append(why)
    return errors


def _check_router(
    plan: SitePlan,
    folder: Path,
    rcfg: dict,
    roots: dict[str, bytes],
    passwords: dict[str, str],
) -> list[str]:
    errors: list[str] = []
    config = folder / "router.json5"
    listen = rcfg.get("listen", {}).get("endpoints", [])
    if listen != [plan.listen]:
        errors.append(f"{config}: listens on {listen}, not [{plan.listen!r}]")
    if plan.listen.rsplit(":", 1)[1] != plan.router.rsplit(":", 1)[1]:
        errors.append(f"{folder.parent / PLAN_FILE}: the router listens on another port than "
                      f"clients connect to ({plan.listen} vs {plan.router})")  # fmt: skip
    if rcfg.get("access_control") != bundle_policy(plan):
        by = "certificates" if plan.transport == "tls" else "user names"
        errors.append(
            f"{config}: access_control is not the one the scenario {plan.scenario!r} gives "
            f"(algo {plan.algo}, runs {plan.run} and {plan.eval_run}, subjects by {by})"
        )
    if plan.transport == "tls":
        link = rcfg.get("transport", {}).get("link", {}).get("tls")
        if link is None or link.get("enable_mtls") is not True:
            return [*errors, f"{config}: transport.link.tls with enable_mtls true is missing"]
        identity = tls.Identity(
            folder / link["listen_private_key"],
            folder / link["listen_certificate"],
            folder / link["root_ca_certificate"],
        )
        errors += tls.check_identity(identity, ROUTER, host=endpoint_host(plan.router))
        trusted = identity.root.read_bytes() if identity.root.is_file() else b""
        for party, root in sorted(roots.items()):
            if root != trusted:
                errors.append(
                    f"{folder.parent / party / 'tls' / tls.CA_CERT}: not the CA the router "
                    f"trusts ({identity.root})"
                )
    else:
        dictionary = folder / "credentials.txt"
        try:
            lines = dictionary.read_text().splitlines()
        except OSError as err:
            return [*errors, f"{dictionary}: not readable ({err})"]
        held = dict(line.split(":", 1) for line in lines if ":" in line)
        for party, password in sorted(passwords.items()):
            if held.get(party) != password:
                errors.append(f"{dictionary}: does not hold {party}'s password")
    return errors
