"""The router's authentication and access control, over real OS processes and a real router.

One router and one client process per role (dso, agents 12 17 19 22 25 on a ring graph,
recorder) serve the whole module; the view's client is started by its own test. Every
negative check is paired with a positive control in the same test (a put that must arrive
through the same processes, after the forbidden one), so it cannot pass because the bus was
down.
"""

from __future__ import annotations

import json
import signal
import stat
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from bus_schema import keys
from deploy.bus import acl, router
from deploy.scenario import processes
from tests.bus_procs import Client

RUN = "t1"
AGENTS = ["12", "17", "19", "22", "25"]
EDGES = [("12", "17"), ("17", "19"), ("19", "22"), ("22", "25"), ("25", "12")]
NEIGHBOURS = processes.neighbours(AGENTS, EDGES)
DELIVER_S = 10.0  # a positive must arrive within this
GRACE_S = 0.5  # after the control arrived, a forbidden message had this long to show up


@dataclass
class Bus:
    run_dir: Path
    endpoint: str
    dso: Client
    agents: dict[str, Client]
    recorder: Client

    def config(self, process: str) -> Path:
        return self.run_dir / "zenoh" / f"{process}.json5"

    @property
    def everyone(self) -> list[Client]:
        return [self.dso, *self.agents.values(), self.recorder]


def received(c: Client, payload: str, timeout_s: float = DELIVER_S) -> bool:
    return (
        c.wait_for(lambda e: e["event"] == "sample" and e["payload"] == payload, timeout_s)
        is not None
    )


@pytest.fixture(scope="module")
def bus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bus]:
    run_dir = tmp_path_factory.mktemp("run")
    proc, endpoint = router.start_router_process(AGENTS, EDGES, run_dir, run=RUN)
    zdir = run_dir / "zenoh"
    clients: list[Client] = []
    try:
        b = Bus(
            run_dir,
            endpoint,
            Client(zdir / "dso.json5"),
            {a: Client(zdir / f"agent-{a}.json5") for a in AGENTS},
            Client(zdir / "recorder.json5"),
        )
        clients = b.everyone
        assert all(c.opened() for c in clients)
        b.dso.call("sub", key=keys.bid_key(RUN, keys.ANY_AGENT))
        b.dso.call("sub", key=keys.ready_key(RUN, keys.ANY_AGENT))
        b.dso.call("watch", key=keys.alive_agent_key(RUN, keys.ANY_AGENT))
        b.dso.call("token", key=keys.alive_dso_key(RUN))
        for a, c in b.agents.items():
            c.call("sub", key=keys.dso_messages(RUN))
            # Every other agent's critic and liveliness, neighbour or not, and the wildcards:
            # only the neighbours' may arrive.
            for other in AGENTS:
                if other != a:
                    c.call("sub", key=keys.critic_key(RUN, other), ring=4)
                    c.call("watch", key=keys.alive_agent_key(RUN, other))
            c.call("sub", key=keys.critic_key(RUN, keys.ANY_AGENT))
            c.call("watch", key=keys.alive_agent_key(RUN, keys.ANY_AGENT))
            c.call("watch", key=keys.alive_dso_key(RUN))
            c.call("token", key=keys.alive_agent_key(RUN, a))
        b.recorder.call("sub", key=keys.everything(RUN))
        yield b
    finally:
        codes = [c.close() for c in clients]
        proc.terminate()
        assert proc.wait(10) == 0, "router did not exit cleanly on SIGTERM"
        assert codes == [0] * len(codes), "a client did not exit cleanly"


# -- configuration files ------------------------------------------------------------------


@pytest.mark.integration
def test_client_configs_are_private_clients_without_scouting(bus: Bus) -> None:
    zdir = bus.run_dir / "zenoh"
    processes = ["dso", "recorder", "view", *(keys.agent_process(a) for a in AGENTS)]
    assert stat.S_IMODE(zdir.stat().st_mode) == 0o700
    passwords = set()
    for p in processes:
        path = bus.config(p)
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        cfg = json.loads(path.read_text())
        assert cfg["mode"] == "client"
        assert cfg["scouting"]["multicast"]["enabled"] is False
        assert cfg["scouting"]["gossip"]["enabled"] is False
        assert cfg["connect"]["endpoints"] == [bus.endpoint]
        assert cfg["transport"]["auth"]["usrpwd"]["user"] == p
        assert cfg["transport"]["shared_memory"] == {"enabled": False}  # it loses samples
        passwords.add(cfg["transport"]["auth"]["usrpwd"]["password"])
    assert len(passwords) == len(processes), "passwords must differ per process"
    for name in ("credentials.txt", "router.json5"):
        assert stat.S_IMODE((zdir / name).stat().st_mode) == 0o600
    router_cfg = json.loads((zdir / "router.json5").read_text())
    assert router_cfg["transport"]["shared_memory"] == {"enabled": False}
    assert bus.endpoint.startswith("tcp/127.0.0.1:")


# -- allowed flows ------------------------------------------------------------------------


@pytest.mark.integration
def test_dso_signal_and_episode_reach_every_agent_and_the_recorder(bus: Bus) -> None:
    for key, payload in [(keys.episode_key(RUN), "episode-1"), (keys.signal_key(RUN), "signal-1")]:
        assert bus.dso.call("pub", key=key, payload=payload, wait=DELIVER_S)["matched"]
        for c in [*bus.agents.values(), bus.recorder]:
            assert received(c, payload), (c.config.name, payload)


@pytest.mark.integration
def test_every_bid_and_ready_reaches_the_dso_and_the_recorder(bus: Bus) -> None:
    for a, c in bus.agents.items():
        for key in (keys.bid_key(RUN, a), keys.ready_key(RUN, a)):
            assert c.call("pub", key=key, payload=f"allowed {key}", wait=DELIVER_S)["matched"]
    for a in AGENTS:
        for key in (keys.bid_key(RUN, a), keys.ready_key(RUN, a)):
            assert received(bus.dso, f"allowed {key}"), key
            assert received(bus.recorder, f"allowed {key}"), key


@pytest.mark.integration
def test_critics_reach_neighbours_and_never_anyone_else(bus: Bus) -> None:
    for a, c in bus.agents.items():
        key = keys.critic_key(RUN, a)
        assert c.call("pub", key=key, payload=f"critic {a}", wait=DELIVER_S)["matched"]
    for a in AGENTS:
        assert received(bus.recorder, f"critic {a}")
        for b in NEIGHBOURS[a]:  # positive: each neighbour hears a on its exact subscription
            assert received(bus.agents[b], f"critic {a}"), (a, "->", b)
    time.sleep(GRACE_S)
    for b, c in bus.agents.items():
        critics = [e for e in c.samples() if e["key"].endswith("/critic")]
        heard = {keys.agent_of(e["key"]) for e in critics} - {b}  # its own: local delivery
        assert heard == NEIGHBOURS[b], f"agent {b} heard critics of {heard}"
    assert not any(e["key"].endswith("/critic") for e in bus.dso.samples())


@pytest.mark.integration
def test_liveliness_dso_sees_agents_agents_see_dso_and_only_neighbours(bus: Bus) -> None:
    alive_agents = {keys.alive_agent_key(RUN, a) for a in AGENTS}
    for k in alive_agents:
        assert bus.dso.wait_for(lambda e, k=k: e.get("key") == k, DELIVER_S), k
    # A liveliness query, from a session without a liveliness subscriber (see live_tokens).
    everyone_alive = {*alive_agents, keys.alive_dso_key(RUN)}
    alive_root = keys.everything_alive(RUN)
    assert set(bus.recorder.call("alive", key=alive_root)["alive"]) == everyone_alive
    for a, c in bus.agents.items():
        assert c.wait_for(lambda e: e.get("key") == keys.alive_dso_key(RUN), DELIVER_S)
        for b in NEIGHBOURS[a]:
            k = keys.alive_agent_key(RUN, b)
            assert c.wait_for(lambda e, k=k: e.get("key") == k, DELIVER_S), (a, k)
    time.sleep(GRACE_S)
    for a, c in bus.agents.items():
        seen = {keys.alive_agent_of(e["key"]) for e in c.samples()} - {None}
        assert seen - {a} == NEIGHBOURS[a], f"agent {a} saw tokens of {seen}"


# -- forbidden flows (each with a positive control) -----------------------------------------


@pytest.mark.integration
def test_agent_cannot_publish_under_another_agents_bid_key(bus: Bus) -> None:
    a12 = bus.agents["12"]
    a12.call("pub", key=keys.bid_key(RUN, "17"), payload="forged 17 by 12", wait=0.0)
    a12.call("pub", key=keys.bid_key(RUN, "12"), payload="control 12", wait=DELIVER_S)
    for c in (bus.dso, bus.recorder):
        assert received(c, "control 12")
    time.sleep(GRACE_S)
    for c in bus.everyone:
        if c is not a12:
            assert not c.samples(payload="forged 17 by 12"), c.config.name


@pytest.mark.integration
def test_recorder_cannot_publish(bus: Bus) -> None:
    forbidden = [
        (keys.signal_key(RUN), "recorder signal"),
        (keys.bid_key(RUN, "12"), "recorder bid"),
        (keys.critic_key(RUN, "12"), "recorder critic"),
    ]
    for key, payload in forbidden:
        bus.recorder.call("pub", key=key, payload=payload, wait=0.0)
    bus.dso.call("pub", key=keys.signal_key(RUN), payload="control dso", wait=DELIVER_S)
    bus.agents["12"].call("pub", key=keys.bid_key(RUN, "12"), payload="control bid", wait=DELIVER_S)
    assert all(received(c, "control dso") for c in bus.agents.values())
    assert received(bus.dso, "control bid")
    time.sleep(GRACE_S)
    for c in [bus.dso, *bus.agents.values()]:
        assert not any(c.samples(payload=p) for _, p in forbidden), c.config.name


@pytest.mark.integration
def test_the_view_hears_the_dsos_messages_and_never_a_bid_ready_or_critic(bus: Bus) -> None:
    view = Client(bus.config("view"))  # its own process, after the module's (less contention)
    try:
        assert view.opened()
        # It asks for everything it must not hear too: only dso/** and alive/dso may arrive.
        for key in (
            keys.dso_messages(RUN),
            keys.bid_key(RUN, keys.ANY_AGENT),
            keys.ready_key(RUN, keys.ANY_AGENT),
            keys.critic_key(RUN, keys.ANY_AGENT),
            keys.bid_key(RUN, "12"),
            keys.critic_key(RUN, "12"),
            keys.agent_messages(RUN, "17"),
            keys.everything(RUN),
        ):
            view.call("sub", key=key)
        view.call("watch", key=keys.alive_dso_key(RUN))
        view.call("watch", key=keys.alive_agent_key(RUN, "12"))
        # Positive first: the DSO's signals reach it (a put right after a new subscription
        # may be lost, so until one arrives), and the DSO's token.
        for i in range(40):
            bus.dso.call("pub", key=keys.signal_key(RUN), payload=f"view probe {i}", wait=0.0)
            if received(view, f"view probe {i}", 0.25):
                break
        else:
            pytest.fail("the view never received the DSO's signal")
        bus.dso.call("pub", key=keys.episode_key(RUN), payload="view episode", wait=DELIVER_S)
        assert received(view, "view episode")
        assert view.wait_for(lambda e: e.get("key") == keys.alive_dso_key(RUN), DELIVER_S)
        for a, c in bus.agents.items():
            for key in (keys.bid_key(RUN, a), keys.ready_key(RUN, a), keys.critic_key(RUN, a)):
                c.call("pub", key=key, payload=f"private {key}", wait=DELIVER_S)
        for a in AGENTS:  # positive: they went through the router
            assert received(bus.dso, f"private {keys.bid_key(RUN, a)}"), a
            assert received(bus.recorder, f"private {keys.critic_key(RUN, a)}"), a
        view.call("pub", key=keys.signal_key(RUN), payload="view forged signal", wait=0.0)
        view.call("pub", key=keys.bid_key(RUN, "12"), payload="view forged bid", wait=0.0)
        bus.dso.call("pub", key=keys.signal_key(RUN), payload="control after view", wait=DELIVER_S)
        assert received(bus.agents["12"], "control after view")
        assert received(view, "control after view")
        time.sleep(GRACE_S)
        # data and liveliness samples, less its own forged puts (delivered in its session)
        heard = {e["key"] for e in view.samples() if not e["payload"].startswith("view forged")}
        public = {keys.episode_key(RUN), keys.signal_key(RUN), keys.alive_dso_key(RUN)}
        assert heard == public, heard - public
        for c in [bus.dso, *bus.agents.values()]:
            assert not c.samples(payload="view forged signal"), c.config.name
            assert not c.samples(payload="view forged bid"), c.config.name
    finally:
        assert view.close() == 0


# -- authentication -----------------------------------------------------------------------


def _variant(bus: Bus, tmp_path: Path, name: str, usrpwd: dict[str, str] | None) -> Path:
    """agent-12's config with its credentials replaced (``None``: no credentials at all)."""
    cfg = json.loads(bus.config("agent-12").read_text())
    if usrpwd is None:
        del cfg["transport"]
    else:
        cfg["transport"]["auth"]["usrpwd"] = usrpwd
    path = tmp_path / f"{name}.json5"
    path.write_text(json.dumps(cfg))
    return path


@pytest.mark.integration
@pytest.mark.parametrize(
    "usrpwd",
    [
        None,
        {"user": "agent-12", "password": "wrong"},
        {"user": "intruder", "password": "wrong"},
    ],
    ids=["no-credentials", "wrong-password", "unknown-user"],
)
def test_bad_credentials_cannot_connect(
    bus: Bus, tmp_path: Path, usrpwd: dict[str, str] | None
) -> None:
    control = Client(bus.config("agent-12"))
    bad = Client(_variant(bus, tmp_path, "bad", usrpwd))
    try:
        assert control.opened(), "the genuine credentials must connect"
        assert not bad.opened(), "bad credentials connected"
    finally:
        assert control.close() == 0
        assert bad.close() == 3


@pytest.mark.integration
def test_sigterm_closes_the_session_and_exits(bus: Bus) -> None:
    c = Client(bus.config("agent-12"))
    assert c.opened()
    c.call("sub", key=keys.dso_messages(RUN))
    # The DSO already has matching subscribers, so its first put may beat the new declaration.
    for i in range(20):
        bus.dso.call("pub", key=keys.signal_key(RUN), payload=f"before sigterm {i}", wait=0.0)
        if received(c, f"before sigterm {i}", 0.25):
            break
    else:
        pytest.fail("the new subscriber never received the DSO's signal")
    t0 = time.monotonic()
    c.proc.send_signal(signal.SIGTERM)
    assert c.proc.wait(10) == 0
    assert time.monotonic() - t0 < 5.0


# -- the policy itself (pure) -----------------------------------------------------------------


def test_policy_allows_agent_exactly_its_keys_and_neighbour_critics() -> None:
    policy = acl.access_control(processes.speakers(AGENTS), EDGES, RUN)
    assert policy["enabled"] is True and policy["default_permission"] == "deny"
    rules = {r["id"]: r for r in policy["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    assert rules["agent-12/put"]["key_exprs"] == sorted(
        [keys.bid_key(RUN, "12"), keys.critic_key(RUN, "12"), keys.ready_key(RUN, "12")]
    )
    assert rules["agent-12/deliver"]["key_exprs"] == sorted(
        [keys.dso_messages(RUN), keys.critic_key(RUN, "17"), keys.critic_key(RUN, "25")]
    )
    assert not any(r["id"].startswith("recorder/put") for r in policy["rules"])
    policy_of = {pol["id"]: pol for pol in policy["policies"]}
    assert set(policy_of) == {"dso", "recorder", "view", *(f"agent-{a}" for a in AGENTS)}
    assert not any(r["id"].startswith("view/put") for r in policy["rules"])
    assert rules["view/deliver"]["key_exprs"] == [keys.dso_messages(RUN)]
    assert rules["view/alive"]["key_exprs"] == [keys.alive_dso_key(RUN)]
    # the DSO's per-bus results are public grid data: the view, the recorder and the agents
    # may hear them (the agents subscribe to dso/episode and dso/signal only, so they do not)
    for rule in ("view/deliver", "agent-12/deliver", "recorder/deliver"):
        exprs = [zenoh.KeyExpr(k) for k in rules[rule]["key_exprs"]]
        assert any(k.includes(zenoh.KeyExpr(keys.buses_key(RUN))) for k in exprs), rule
    for pol in policy["policies"]:
        assert all(rid in rules and rid.startswith(pol["id"] + "/") for rid in pol["rules"])


def test_policy_for_a_centralised_learner_and_invalid_graphs() -> None:
    central = acl.roles({"learner": AGENTS}, EDGES, RUN)["learner"]
    assert len(central.publishes) == 3 * len(AGENTS)
    assert central.subscribes == [keys.dso_messages(RUN)]  # no one outside to hear
    with pytest.raises(ValueError, match="'99'"):
        acl.access_control(processes.speakers(AGENTS), [("12", "99")], RUN)
    with pytest.raises(ValueError, match="spoken for by both"):
        acl.access_control({"agent-a": ["12"], "agent-b": ["12"]}, [], RUN)
