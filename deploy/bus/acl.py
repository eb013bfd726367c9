"""The router's access-control policy, generated from the roles and the communication graph.

The router enforces the privacy split (docs/design.md#access-control): default deny, then one
subject per process (matched by its Zenoh user name or, over TLS, its certificate's common
name) with allow rules for exactly what it may do.

How Zenoh 1.10 applies the rules on the router (each point verified by experiment; the tests in
tests/test_router_acl.py exercise the resulting policy):

- a client's ``put`` is *ingress* at the router (subject = the publisher), its delivery to a
  subscriber is *egress* (subject = the subscriber); both must be allowed;
- a client's ``declare_subscriber`` is ingress; the router forwarding that declaration to a
  publishing client is ``declare_subscriber`` egress towards the publisher. A client only
  sends a put when it knows of a matching subscriber (and its matching status only turns true
  then), so without that egress rule nothing is delivered;
- liveliness: ``liveliness_token`` ingress from the token's owner and egress to each watcher
  (this also carries the tokens already alive to a subscriber with history);
  ``declare_liveliness_subscriber`` and ``liveliness_query`` ingress from the watcher; the
  query's answers need no ``reply`` rule.

A rule matches a message only if the rule's key expression *includes* the message's key: a
subscription to a superset (``agent/*/critic`` for an agent) is denied outright, so agents
subscribe to each neighbour's critic key one by one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

from bus_schema import keys
from deploy.scenario.processes import neighbours

DSO = "dso"
RECORDER = "recorder"
REPLAY = "replay"
VIEW = "view"


@dataclass(frozen=True)
class Role:
    """What one process may do on the bus (key expressions)."""

    publishes: list[str]
    tokens: list[str]
    subscribes: list[str]
    watches: list[str]


def roles(
    speakers: Mapping[str, Sequence[str]],
    edges: Sequence[tuple[str, str]],
    run: str = keys.ANY_RUN,
    replay_run: str | None = None,
) -> dict[str, Role]:
    """The role of every process: ``dso``, ``recorder``, ``view`` and each key of ``speakers``.

    ``speakers`` maps each agent process (its Zenoh username) to the agent ids it publishes
    for: normally ``{"agent-12": ["12"], ...}``; a centralised learner speaks for all agents.
    ``edges`` is the communication graph between agent ids; ``run`` a run id or ``"*"``.

    - ``dso`` puts ``lcdm/<run>/dso/**``, announces ``alive/dso``, receives every agent's bid
      and ready note and watches agent liveliness;
    - an agent process puts only its own agents' bid/ready/critic, announces their liveliness,
      receives ``dso/**`` and the critic of its graph neighbours only, watches the DSO's and
      its neighbours' liveliness;
    - ``recorder`` receives (and watches) everything of the run and may publish nothing;
    - ``view`` (``lcdm view``) receives only the DSO's public messages (``dso/**``: episode
      starts, signals and clearings) and watches only the DSO's token: never a bid, a ready
      note or a critic; it may publish nothing;
    - ``replay`` (only if ``replay_run`` is given: ``lcdm replay``) may put and announce
      anything under ``lcdm/<replay_run>/`` and nothing else, and receives what every agent
      receives from the DSO (``dso/**`` of that run: ``lcdm replay --into dso`` answers a
      live DSO's Signals), nothing else.
    """
    keys.check_run(run)
    owner: dict[str, str] = {}
    for proc, ids in speakers.items():
        if proc in (DSO, RECORDER, REPLAY, VIEW):
            raise ValueError(f"speaker {proc!r}: reserved process name")
        for a in ids:
            keys.check_agent(a)
            if a in owner:
                raise ValueError(f"agent {a!r} spoken for by both {owner[a]!r} and {proc!r}")
            owner[a] = proc
    adj = neighbours(list(owner), edges)
    out = {
        DSO: Role(
            publishes=[keys.dso_messages(run)],
            tokens=[keys.alive_dso_key(run)],
            subscribes=[keys.bid_key(run, keys.ANY_AGENT), keys.ready_key(run, keys.ANY_AGENT)],
            watches=[keys.alive_agent_key(run, keys.ANY_AGENT)],
        ),
        RECORDER: Role(
            publishes=[],
            tokens=[],
            subscribes=[keys.everything(run)],
            watches=[keys.everything_alive(run)],
        ),
        VIEW: Role(
            publishes=[],
            tokens=[],
            subscribes=[keys.dso_messages(run)],
            watches=[keys.alive_dso_key(run)],
        ),
    }
    if replay_run is not None:
        out[REPLAY] = Role(
            publishes=[keys.everything(replay_run)],
            tokens=[keys.everything_alive(replay_run)],
            subscribes=[keys.dso_messages(replay_run)],
            watches=[],
        )
    for proc, ids in speakers.items():
        heard = sorted(set().union(*(adj[a] for a in ids)) - set(ids))
        out[proc] = Role(
            publishes=[
                k(run, a) for a in ids for k in (keys.bid_key, keys.ready_key, keys.critic_key)
            ],
            tokens=[keys.alive_agent_key(run, a) for a in ids],
            subscribes=[keys.dso_messages(run), *(keys.critic_key(run, b) for b in heard)],
            watches=[keys.alive_dso_key(run), *(keys.alive_agent_key(run, b) for b in heard)],
        )
    return out


def _intersects(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": sorted(set(key_exprs)),
    }


def _role_rules(name: str, role: Role, others: list[Role]) -> list[dict[str, Any]]:
    """Allow rules for one process: what it may put/announce and what it may receive/watch."""
    rules = []
    if role.publishes:
        rules.append(_rule(f"{name}/put", ["put"], "ingress", role.publishes))
        # A client puts only when it knows of a matching subscriber, so it must be told of
        # the subscriptions that may receive its keys (and of no others).
        matching = [
            s
            for other in others
            for s in other.subscribes
            if any(_intersects(s, p) for p in role.publishes)
        ]
        if matching:
            rules.append(_rule(f"{name}/matching", ["declare_subscriber"], "egress", matching))
    if role.tokens:
        rules.append(_rule(f"{name}/token", ["liveliness_token"], "ingress", role.tokens))
    if role.subscribes:
        rules.append(_rule(f"{name}/subscribe", ["declare_subscriber"], "ingress", role.subscribes))
        rules.append(_rule(f"{name}/deliver", ["put"], "egress", role.subscribes))
    if role.watches:
        watch = ["declare_liveliness_subscriber", "liveliness_query"]
        rules.append(_rule(f"{name}/watch", watch, "ingress", role.watches))
        rules.append(_rule(f"{name}/alive", ["liveliness_token"], "egress", role.watches))
    return rules


Identified = Literal["usernames", "cert_common_names"]
"""How the router knows a process: its Zenoh user name (``--transport tcp``) or the common
name of its TLS client certificate (``--transport tls``); either way, its process name."""


def _joined(a: Role, b: Role) -> Role:
    return Role(
        a.publishes + b.publishes, a.tokens + b.tokens, a.subscribes + b.subscribes,
        a.watches + b.watches,
    )  # fmt: skip


def access_control(
    speakers: Mapping[str, Sequence[str]],
    edges: Sequence[tuple[str, str]],
    run: str = keys.ANY_RUN,
    replay_run: str | None = None,
    by: Identified = "usernames",
    more_runs: Sequence[str] = (),
) -> dict[str, Any]:
    """The router's ``access_control`` config section (Zenoh 1.x schema): default deny, one
    subject per process (its user name, or its certificate's common name: ``by``) allowed
    exactly what its ``roles`` entry says, under ``run`` and under each of ``more_runs`` (a
    sites bundle's router serves the training run and its evaluation run ``<run>-eval``)."""
    by_name = roles(speakers, edges, run, replay_run)
    for other in more_runs:
        for name, role in roles(speakers, edges, other).items():
            by_name[name] = _joined(by_name[name], role)
    role_rules = {
        name: _role_rules(name, role, [r for n, r in by_name.items() if n != name])
        for name, role in by_name.items()
    }
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [r for rs in role_rules.values() for r in rs],
        "subjects": [{"id": p, by: [p]} for p in role_rules],
        "policies": [
            {"id": p, "subjects": [p], "rules": [r["id"] for r in rs]}
            for p, rs in role_rules.items()
        ],
    }


def put_rights(policy: Mapping[str, Any], message: str = "put") -> dict[str, list[str]]:
    """Subject -> the key expressions it may put under (``message="liveliness_token"``: announce
    a token under), read back from an ``access_control`` section: what the router enforced,
    which the audit checks a recording against."""
    rules = {r["id"]: r for r in policy["rules"]}
    return {
        p["subjects"][0]: sorted(
            k
            for rid in p["rules"]
            if message in rules[rid]["messages"] and "ingress" in rules[rid]["flows"]
            for k in rules[rid]["key_exprs"]
        )
        for p in policy["policies"]
    }
