"""``lcdm up --hosts netns``: every process of a run on its own host (a Linux network namespace).

The router's namespace holds a bridge with the router's address; every other process gets a
namespace of its own, joined to the bridge by a veth pair, with its own address on the same
subnet, so the processes talk over real IP links as they would across machines. A partition
fault takes one process's link down (``link``). Everything is named after the run and removed
on exit, also when the run fails; what a SIGKILLed run left is removed when it is resumed.
Needs root and ``ip netns`` (iproute2).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import zlib
from pathlib import Path
from types import TracebackType

ROUTER = "router"
SUBNET = "10.77.0"
"""The /24 of a run's namespaces; the router's bridge is .1. It exists only inside them."""
PORT = 7447


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def unavailable() -> str | None:
    """Why ``--hosts netns`` cannot run here (None when it can)."""
    if os.geteuid() != 0:
        return "--hosts netns needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "--hosts netns needs iproute2 (the ip command)"
    probe = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"--hosts netns: ip netns is not available ({probe.stderr.strip()})"
    return None


class Hosts:
    """The namespaces of one run: ``with Hosts(run, names) as hosts: ...``."""

    def __init__(self, run: str, names: list[str]) -> None:
        self.run = run
        self.names = [ROUTER, *(n for n in names if n != ROUTER)]
        if len(self.names) > 250:
            raise ValueError(f"--hosts netns: {len(self.names)} processes do not fit one /24")
        tag = f"{zlib.crc32(run.encode()) & 0xFFFF:04x}"
        self._veth = {n: f"lc{tag}{i}" for i, n in enumerate(self.names)}
        self.address = {n: f"{SUBNET}.{i + 1}" for i, n in enumerate(self.names)}
        self._made: list[str] = []

    def namespace(self, name: str) -> str:
        return f"lcdm-{self.run}-{name}"

    @property
    def listen(self) -> str:
        """The router's endpoint, as every other namespace reaches it."""
        return f"tcp/{self.address[ROUTER]}:{PORT}"

    def __enter__(self) -> Hosts:
        self.create()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.remove()

    def create(self) -> None:
        """Make the namespaces, the bridge and the links; RuntimeError saying why it cannot
        (what was made is removed again)."""
        if (why := unavailable()) is not None:
            raise RuntimeError(why)
        clear_leftovers(self.run)
        try:
            self._create()
        except BaseException:
            self.remove()
            raise

    def _create(self) -> None:
        hub = self.namespace(ROUTER)
        for name in self.names:
            ns = self.namespace(name)
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "addr", "add", f"{self.address[ROUTER]}/24", "dev", "br0")
        _ip("-n", hub, "link", "set", "br0", "up")
        for name in self.names[1:]:
            ns, veth = self.namespace(name), self._veth[name]
            # created in the router's namespace, one end moved to the process's
            _ip("-n", hub, "link", "add", f"{veth}h", "type", "veth", "peer", "name", veth)
            _ip("-n", hub, "link", "set", veth, "netns", ns)
            _ip("-n", hub, "link", "set", f"{veth}h", "master", "br0")
            _ip("-n", hub, "link", "set", f"{veth}h", "up")
            _ip("-n", ns, "addr", "add", f"{self.address[name]}/24", "dev", veth)
            _ip("-n", ns, "link", "set", veth, "up")

    def remove(self) -> None:
        """Delete every namespace made (their links go with them); errors are ignored."""
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._made.clear()

    def wrap(self, name: str, argv: list[str]) -> list[str]:
        """``argv`` run inside ``name``'s namespace (``ip netns exec`` execs it: same pid)."""
        return ["ip", "netns", "exec", self.namespace(name), *argv]

    def link(self, name: str, up: bool) -> None:
        """Take ``name``'s link to the bridge down or bring it back up (a partition)."""
        _ip("-n", self.namespace(name), "link", "set", self._veth[name], "up" if up else "down")


def leftover(run: str) -> list[str]:
    """Namespaces of ``run`` that still exist (for tests: none after a run)."""
    names = Path("/var/run/netns")
    return sorted(p.name for p in names.glob(f"lcdm-{run}-*")) if names.exists() else []


def clear_leftovers(run: str) -> None:
    """Delete the namespaces a killed deployment of ``run`` left behind (SIGKILL gives it no
    chance to), so the run can be resumed; RuntimeError naming the namespace if a process
    still lives in one (the run is up elsewhere: its namespaces are not this one's to take)."""
    stale = leftover(run)
    for ns in stale:
        done = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
        if pids := done.stdout.split():
            raise RuntimeError(
                f"--hosts netns: namespace {ns} of run {run} still holds processes "
                f"{' '.join(pids)}: is this run up elsewhere?"
            )
    for ns in stale:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
