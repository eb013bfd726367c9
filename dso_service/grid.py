"""The distribution network and its assets as arrays: what the OPF (8)-(18) and the carbon flow
(19)-(26) need, read from pandapower (a built-in network or a scenario's feeder,
``dso_service.feeder``) and its assets (Section IV, Table I, and the values the paper omits,
each documented in the asset TOML).

Per unit: ``base_mva`` from the asset file and each bus's ``vn_kv``. Branch impedances,
charging and transformer taps are taken from pandapower's branch model as its public PYPOWER
converter (``to_ppc``) exports it (on its ``sn_mva``, rescaled to ``base_mva``), so the OPF
and ``runpp`` on :meth:`Grid.to_pandapower` model the same physics.
"""

from __future__ import annotations

import copy
import hashlib
import io
import os
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from functools import cache
from importlib import metadata, resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bus_schema.files import atomic_write_bytes
from dso_service.assets import AssetFile
from dso_service.feeder import Feeder, Network, feeder_of

if TYPE_CHECKING:
    import pandapower as pp


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Grid:
    """A radial network with its assets; bus 0 is the substation (external grid, (11)).

    Branches (lines, then transformers) are oriented away from the substation:
    ``from_bus[l]`` is the upstream end. A branch is a series impedance ``r + jx`` with an ideal
    transformer whose squared-ratio factors ``tau_from``/``tau_to`` scale the squared voltage at
    each end (1 for lines; 1/tap^2 on the tapped side of a transformer at its fixed tap), and
    total charging susceptance ``b_pu`` split half to each end. All in per unit on ``base_mva``.
    """

    name: str
    base_mva: float
    bus_names: list[str]
    v_sub_pu: float
    v_min_pu: float
    v_max_pu: float
    from_bus: np.ndarray
    to_bus: np.ndarray
    r_pu: np.ndarray
    x_pu: np.ndarray
    b_pu: np.ndarray
    tau_from: np.ndarray
    tau_to: np.ndarray
    i_max_pu: np.ndarray
    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    q_shunt_mvar: np.ndarray
    gen_bus: np.ndarray
    gen_kind: list[str]
    gen_a_usd_per_mw2h: np.ndarray
    gen_b_usd_per_mwh: np.ndarray
    gen_c_usd_per_h: np.ndarray
    gen_p_min_mw: np.ndarray
    gen_p_max_mw: np.ndarray
    gen_q_min_mvar: np.ndarray
    gen_q_max_mvar: np.ndarray
    gen_ef_t_per_mwh: np.ndarray
    res_bus: np.ndarray
    res_kind: list[str]
    res_capacity_mw: np.ndarray
    res_cost_usd_per_mwh: np.ndarray
    res_ef_t_per_mwh: np.ndarray
    p_grid_max_mw: float
    voll_usd_per_mwh: float
    _net: Callable[[], pp.pandapowerNet] = field(repr=False)  # the bare net it was built on
    _index: dict[str, int] = field(repr=False)

    @property
    def n_bus(self) -> int:
        return len(self.bus_names)

    @property
    def n_line(self) -> int:
        return len(self.from_bus)

    @property
    def n_gen(self) -> int:
        return len(self.gen_bus)

    @property
    def n_res(self) -> int:
        return len(self.res_bus)

    def bus_index(self, name: str) -> int:
        """Position of the bus named ``name`` (``str`` of pandapower index for ieee33)."""
        if name not in self._index:
            raise ValueError(f"bus {name!r} is not a bus of network {self.name}")
        return self._index[name]

    def check_buses(self, names: list[str], field: str) -> None:
        """Raise naming ``field`` and every name in ``names`` that is not a bus here."""
        if unknown := [n for n in names if n not in self._index]:
            shown = ", ".join(self.bus_names[:40]) + (" ..." if self.n_bus > 40 else "")
            raise ValueError(
                f"{field}: {unknown} are not buses of network {self.name} (its buses: {shown})"
            )

    def to_pandapower(self) -> pp.pandapowerNet:
        """A fresh pandapower net of the network alone: buses in this order (index = position),
        the external grid at bus 0 at ``v_sub_pu``, lines (``max_i_ka`` = the OPF's limit; a
        line open at one end ends at a stub bus) and transformers; no loads, generators,
        shunts or switches."""
        return copy.deepcopy(self._net())


def _raw(feeder: Feeder) -> pp.pandapowerNet:
    """The feeder's pandapower net as its source gives it, with the feeder's switch states and
    its buses named as the feeder says."""
    import pandapower as pp
    import pandapower.networks as pn

    if feeder.function is None:
        net = pp.from_json(feeder.source)
    else:
        make = getattr(pn, feeder.function, None)
        if not callable(make):
            raise ValueError(f"{feeder.name}: source: pandapower.networks has no {feeder.function}")
        try:
            net = make(**feeder.kwargs)
        except TypeError as err:
            raise ValueError(f"{feeder.name}: kwargs {feeder.kwargs}: {err}") from None
    if feeder.bus_names == "index":
        net.bus["name"] = [str(i) for i in net.bus.index]
    for key, state in feeder.switches.items():
        named = net.switch.index[net.switch.name.astype(str) == key]
        if len(named) == 0 and key.isdigit() and int(key) in net.switch.index:
            named = [int(key)]
        if len(named) != 1:
            known = sorted(str(n) for n in net.switch.name.dropna())
            raise ValueError(
                f"{feeder.name}: switches: {key!r} names {len(named)} switches, not one "
                f"(named switches: {known}; an unnamed one by its index)"
            )
        net.switch.loc[named[0], "closed"] = state == "closed"
    return net


_NOT_MODELLED = {
    "gen": "the network's own units are not used: place them as [[gen]] / [[res]] in the "
    "assets and remove them from the network (or set them out of service)",
    "sgen": "the network's own units are not used: place them as [[gen]] / [[res]] in the "
    "assets and remove them from the network (or set them out of service)",
    "storage": "storage is not modelled: remove it or set it out of service",
    "motor": "motors are not modelled: model them as loads",
    "asymmetric_load": "unbalanced elements are not modelled (a balanced OPF)",
    "asymmetric_sgen": "unbalanced elements are not modelled (a balanced OPF)",
    "ward": "network equivalents are not modelled",
    "xward": "network equivalents are not modelled",
    "trafo3w": "three-winding transformers are not modelled: replace each by two-winding ones",
    "impedance": "impedance elements are not modelled: model them as lines",
    "dcline": "DC lines are not modelled",
    "tcsc": "FACTS devices are not modelled",
    "svc": "FACTS devices are not modelled",
    "ssc": "FACTS devices are not modelled",
    "vsc": "converters are not modelled",
    "controller": "controllers are not modelled: the OPF keeps every transformer at its "
    "tap_pos; remove the controller (and set tap_pos where it should stay)",
}
"""Elements the DistFlow OPF (8)-(18) has no model for, and what to do instead."""


def _element(net: pp.pandapowerNet, table: str, i: int) -> str:
    name = net[table].name.at[i] if "name" in net[table] else None
    return f"{table} {name!r} (index {i})" if isinstance(name, str) and name else f"{table} {i}"


def _refuse_unmodelled(net: pp.pandapowerNet, name: str) -> None:
    """Raise naming the first in-service element the OPF does not model, and the remedy."""
    for table, why in _NOT_MODELLED.items():
        df = net.get(table)
        if df is None or not len(df):
            continue
        live = df.index[df.in_service.astype(bool)] if "in_service" in df else df.index
        if len(live):
            raise ValueError(f"{name}: {_element(net, table, live[0])}: {why}")
    checks = [
        ("load", lambda d: d[[c for c in d if c.startswith("const_")]].abs().sum(axis=1) > 0,
         "voltage-dependent load (const_z/const_i percent) is not modelled: constant power only"),
        ("shunt", lambda d: d.p_mw != 0, "shunt conductance (p_mw) is not modelled"),
        ("line", lambda d: d.g_us_per_km != 0 if "g_us_per_km" in d else d.index < 0,
         "line conductance (g_us_per_km) is not modelled: set it to 0"),
        ("trafo", lambda d: d.pfe_kw != 0,
         "its iron losses (pfe_kw) are not modelled: set pfe_kw = 0 (its no-load loss is "
         "then not counted)"),
        ("trafo", lambda d: d.oltc.fillna(False).astype(bool) if "oltc" in d else d.index < 0,
         "an on-load tap changer (oltc) is not modelled: the OPF keeps the tap at tap_pos; "
         "set oltc = False"),
    ]  # fmt: skip
    for table, bad, why in checks:
        df = net[table]
        hit = df.index[df.in_service.astype(bool) & bad(df)] if len(df) else []
        if len(hit):
            raise ValueError(f"{name}: {_element(net, table, hit[0])}: {why}")


def _apply_switches(net: pp.pandapowerNet, name: str) -> None:
    """Switches as pandapower models them, on plain branches: a line open at one end stays
    energised from the other, so that end moves to a stub bus of its own (no load; its
    charging stays in the model, as in pandapower's power flow); a line open at both ends and
    a transformer with an open switch go out of service; a closed bus-bus switch is refused."""
    import pandapower as pp

    if "switch" not in net or not len(net.switch):
        return
    sw = net.switch
    closed = sw.closed.astype(bool)
    for i in sw.index[(sw.et == "b") & closed]:
        raise ValueError(
            f"{name}: {_element(net, 'switch', i)} closes bus {sw.bus.at[i]} onto bus "
            f"{sw.element.at[i]}: the OPF has no zero-impedance branch; fuse the two buses "
            f"(pandapower.toolbox.fuse_buses) and save the network, or open the switch"
        )
    for et, table in (("t", "trafo"), ("t3", "trafo3w")):
        opened = sw.element[(sw.et == et) & ~closed].unique()
        if len(opened):
            net[table].loc[opened, "in_service"] = False
    open_ends: dict[int, set[int]] = {}
    for i in sw.index[(sw.et == "l") & ~closed]:
        open_ends.setdefault(int(sw.element.at[i]), set()).add(int(sw.bus.at[i]))
    for line, ends in open_ends.items():
        if not net.line.in_service.at[line]:
            continue
        if len(ends) == 2:
            net.line.at[line, "in_service"] = False
            continue
        (bus,) = ends
        stub = pp.create_bus(net, vn_kv=net.bus.vn_kv.at[bus], name=f"open end of line {line}")
        side = "from_bus" if net.line.from_bus.at[line] == bus else "to_bus"
        net.line.at[line, side] = stub
    net.switch = sw.iloc[0:0]


def _bare(raw: pp.pandapowerNet, name: str, assets: AssetFile) -> pp.pandapowerNet:
    """The network alone, switches applied, out-of-service elements dropped, buses re-indexed
    0..n-1 with the external grid's bus first; raises naming any element the OPF does not
    model and any loop or cut-off bus."""
    from pandapower.toolbox import reindex_buses

    net = copy.deepcopy(raw)
    _apply_switches(net, name)
    _refuse_unmodelled(net, name)
    for table in ("load", "shunt", "poly_cost", "pwl_cost", "measurement"):
        if table in net:
            net[table] = net[table].iloc[0:0]
    for table in ("line", "trafo", "ext_grid", "bus"):
        net[table] = net[table][net[table].in_service.astype(bool)]
    if len(net.ext_grid) != 1:
        raise ValueError(f"{name}: expected one external grid in service, got {len(net.ext_grid)}")
    sub = net.ext_grid.bus.iloc[0]
    order = [sub, *[b for b in net.bus.index if b != sub]]
    pos = {old: new for new, old in enumerate(order)}
    ends = [("line", net.line, "from_bus", "to_bus"), ("trafo", net.trafo, "hv_bus", "lv_bus")]
    for table, df, f, t in ends:
        for i in df.index[~df[f].isin(pos) | ~df[t].isin(pos)]:
            raise ValueError(f"{name}: {_element(net, table, i)} ends at an out-of-service bus")
    branches = [(table, i) for table, df, *_ in ends for i in df.index]
    tree = _tree(
        len(order), np.array([[pos[df[f].at[i]], pos[df[t].at[i]]] for _, df, f, t in ends
                              for i in df.index]).reshape(-1, 2)
    )  # fmt: skip
    bus = [str(net.bus.name.at[b]) for b in order]
    if tree.loop:
        lines = ", ".join(_element(net, *branches[k]) for k in tree.loop)
        buses = ", ".join(bus[b] for b in tree.loop_buses)
        raise ValueError(
            f"{name}: not radial with its switches as given: {lines} close a loop through "
            f"buses {buses}; open a switch on one of them (the scenario's network.switches) "
            f"or take one out of service"
        )
    if tree.unreached:
        cut = ", ".join(bus[b] for b in tree.unreached)
        raise ValueError(
            f"{name}: buses {cut} are not connected to the external grid at bus {bus[0]} with "
            f"the switches as given: close a switch to them or remove them"
        )
    reindex_buses(net, pos)
    net.bus = net.bus.sort_index()
    if assets.line_max_i_ka is not None:
        net.line["max_i_ka"] = assets.line_max_i_ka
    elif len(bad := net.line.index[~np.isfinite(net.line.max_i_ka) | (net.line.max_i_ka <= 0)]):
        raise ValueError(
            f"{name}: {_element(net, 'line', bad[0])} has no ampacity (max_i_ka): give one, or "
            f"line_max_i_ka in the assets"
        )
    net.line["max_loading_percent"] = 100.0
    return net


@dataclass(frozen=True)
class _Tree:
    """Breadth-first search from bus 0 over branch ends [L, 2]: per branch, whether its
    (from, to) points away from bus 0; the branches and buses of the first loop met (none for
    a tree) and the buses not reached."""

    forward: np.ndarray
    loop: list[int]
    loop_buses: list[int]
    unreached: list[int]


def _tree(n_bus: int, ends: np.ndarray) -> _Tree:
    adj: list[list[int]] = [[] for _ in range(n_bus)]
    for k, (f, t) in enumerate(ends):
        adj[f].append(k)
        adj[t].append(k)
    forward = np.zeros(len(ends), dtype=bool)
    parent = np.full(n_bus, -1)  # the branch a bus was reached over
    depth = np.full(n_bus, -1)
    depth[0] = 0
    queue = [0]
    while queue:
        u = queue.pop(0)
        for k in adj[u]:
            if k == parent[u]:
                continue
            f, t = ends[k]
            w = t if f == u else f
            if depth[w] < 0:
                depth[w], parent[w], forward[k] = depth[u] + 1, k, f == u
                queue.append(w)
            elif parent[w] != k:  # a second path to w: walk both ends up to where they meet
                sides: list[tuple[list[int], list[int]]] = [([u], []), ([w], [])]
                while sides[0][0][-1] != sides[1][0][-1]:
                    buses, edges = max(sides, key=lambda side: depth[side[0][-1]])
                    edges.append(int(parent[buses[-1]]))
                    buses.append(int(ends[edges[-1]].sum() - buses[-1]))
                (bus_u, edge_u), (bus_w, edge_w) = sides  # around the loop: meet..u, w..meet
                loop = [*edge_u[::-1], k, *edge_w]
                return _Tree(forward, loop, [*bus_u[::-1], *bus_w[:-1]], [])
    return _Tree(forward, [], [], [int(b) for b in np.flatnonzero(depth < 0)])


@cache
def load_grid(network: Network) -> Grid:
    """The network (a built-in name or a feeder) with its assets (cached; a Grid is immutable).

    Built from pandapower once per machine and kept in ``grid_cache_dir()`` under a key of
    everything it is derived from (pandapower's version, the feeder: its network file or
    function and arguments, switches, bus naming and assets, and this module's, the feeder's
    and the asset schema's source), so a DSO starts without loading pandapower (3-4 s of CPU a
    start) and any change to those inputs builds it again."""
    feeder = feeder_of(network)
    path = grid_cache_dir() / f"{feeder.name}-{_inputs_digest(feeder)}.npz"
    if path.exists():
        return _read_grid(path, feeder)
    grid = build_grid(feeder.name, _raw(feeder), feeder.assets)
    atomic_write_bytes(path, _grid_bytes(grid))
    return grid


def grid_cache_dir() -> Path:
    """``$LCDM_CACHE_DIR``, else ``$XDG_CACHE_HOME/lcdm``, else ``~/.cache/lcdm``."""
    if d := os.environ.get("LCDM_CACHE_DIR"):
        return Path(d)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lcdm"


def _inputs_digest(feeder: Feeder) -> str:
    package = resources.files("dso_service")
    inputs = [
        metadata.version("pandapower").encode(),  # covers a pandapower.networks function
        feeder.model_dump_json().encode(),
        Path(__file__).read_bytes(),
        *((package / m).read_bytes() for m in ("assets.py", "feeder.py")),
    ]
    if feeder.function is None:
        inputs.append(Path(feeder.source).read_bytes())
    return hashlib.sha256(b"\0".join(inputs)).hexdigest()[:16]


_ARRAYS = [f.name for f in fields(Grid) if not f.name.startswith("_")]


def _grid_bytes(grid: Grid) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=False, **{k: np.asarray(getattr(grid, k)) for k in _ARRAYS})
    return buf.getvalue()


def _read_grid(path: Path, feeder: Feeder) -> Grid:
    """The Grid ``_grid_bytes`` wrote; ``to_pandapower`` builds its net when first asked."""
    kinds = {f.name: f.type for f in fields(Grid)}  # annotations as written (strings)
    read: dict[str, Callable[[np.ndarray], Any]] = {"list[str]": lambda v: [str(x) for x in v]}
    read |= {"float": float, "str": str, "np.ndarray": _readonly}
    with np.load(path, allow_pickle=False) as z:
        values = {k: read[kinds[k]](z[k]) for k in _ARRAYS}
    return Grid(
        **values,
        _net=cache(lambda: _bare(_raw(feeder), feeder.name, feeder.assets)),
        _index={b: i for i, b in enumerate(values["bus_names"])},
    )


def build_grid(name: str, raw: pp.pandapowerNet, assets: AssetFile) -> Grid:
    """A Grid from a radial pandapower net (buses named in ``bus.name``, one external grid,
    loads and shunts summed per bus) and its assets; raises naming what it cannot model."""
    from pandapower.converter.pypower import to_ppc
    from pandapower.pypower import idx_brch, idx_bus

    net = _bare(raw, name, assets)
    bus_names = [str(x) for x in net.bus.name]  # names travel with the re-indexed rows
    if len(set(bus_names)) != len(bus_names):
        raise ValueError(f"{name}: bus names are not unique")
    index = {b: i for i, b in enumerate(bus_names)}
    n_bus = len(bus_names)

    # pandapower's branch model (lines, then trafos) on sn_mva and bus vn_kv, as its public
    # PYPOWER converter exports it: the same equations its power flow solves
    ppc = to_ppc(copy.deepcopy(net), init="flat", calculate_voltage_angles=True)
    ppc_bus = ppc["bus"]
    if len(ppc_bus) != n_bus or not np.array_equal(ppc_bus[:, idx_bus.BUS_I], np.arange(n_bus)):
        raise ValueError(f"{name}: pandapower merged or reordered buses")
    if not np.allclose(ppc_bus[:, idx_bus.BASE_KV], net.bus.vn_kv.to_numpy()):
        raise ValueError(f"{name}: pandapower's bus voltage bases differ from bus.vn_kv")
    br = ppc["branch"]
    extra = ("branch_r_asym", "branch_x_asym", "branch_g", "branch_g_asym", "branch_b_asym")
    # a phase shift (SHIFT) is left out: in a tree it only turns the angles downstream of its
    # transformer, and DistFlow has no angles (voltage magnitudes and flows are unchanged)
    if nonzero := [k for k in extra if k in ppc]:
        raise ValueError(f"{name}: branch {', '.join(nonzero)} nonzero; not modelled")
    f = br[:, idx_brch.F_BUS].real.astype(int)
    t = br[:, idx_brch.T_BUS].real.astype(int)
    tap = br[:, idx_brch.TAP].real
    tap = np.where(tap == 0, 1.0, tap)
    forward = _tree(n_bus, np.stack([f, t], axis=1)).forward  # a tree: _bare checked
    tau_f = 1.0 / tap**2  # pypower: ideal transformer on the F_BUS side
    from_bus = np.where(forward, f, t)
    to_bus = np.where(forward, t, f)
    tau_from = np.where(forward, tau_f, 1.0)
    tau_to = np.where(forward, 1.0, tau_f)

    base = assets.base_mva
    z_to_base = base / float(net.sn_mva)  # ppc impedances are on sn_mva
    vn = net.bus.vn_kv.to_numpy()
    n_l = len(net.line)
    i_max_pu = np.empty(len(br))
    i_base_line = base / (np.sqrt(3) * vn[net.line.from_bus.to_numpy()])  # kA
    i_max_pu[:n_l] = net.line.max_i_ka.to_numpy() * net.line.parallel.to_numpy() / i_base_line
    if len(net.trafo):
        i_max_pu[n_l:] = net.trafo.sn_mva.to_numpy() / base * assets.trafo_max_loading_percent / 100
    if len(br) != n_l + len(net.trafo):
        raise ValueError(
            f"{name}: {len(br)} branches but {n_l} lines and {len(net.trafo)} transformers"
        )

    def per_bus(table: str, col: str, factor: str) -> np.ndarray:
        """Sum of ``col`` x ``factor`` (load scaling, shunt step) per bus, in-service rows."""
        out = np.zeros(n_bus)
        if table in raw and len(raw[table]):
            df = raw[table]
            df = df[df.in_service.astype(bool) & raw.bus.in_service.loc[df.bus].to_numpy()]
            pos = [index[str(raw.bus.name.at[b])] for b in df.bus]
            np.add.at(out, pos, df[col].to_numpy() * df[factor].to_numpy())
        return out

    units = [(f"gen[{k}]", u) for k, u in enumerate(assets.gen)]
    units += [(f"res[{k}]", u) for k, u in enumerate(assets.res)]
    for where, u in units:
        if u.bus not in index:
            raise ValueError(f"{name}: assets {where}: bus {u.bus!r} is not a bus of the network")
    gens = [(index[u.bus], u.kind, assets.gen_kind[u.kind]) for u in assets.gen]
    res = [(index[u.bus], u.kind, assets.res_kind[u.kind], u.capacity_mw) for u in assets.res]
    arr = np.array
    return Grid(
        name=name,
        base_mva=base,
        bus_names=bus_names,
        v_sub_pu=float(net.ext_grid.vm_pu.iloc[0]),
        v_min_pu=assets.v_min_pu,
        v_max_pu=assets.v_max_pu,
        from_bus=_readonly(from_bus),
        to_bus=_readonly(to_bus),
        r_pu=_readonly(br[:, idx_brch.BR_R].real * z_to_base),
        x_pu=_readonly(br[:, idx_brch.BR_X].real * z_to_base),
        b_pu=_readonly(br[:, idx_brch.BR_B].real / z_to_base),
        tau_from=_readonly(tau_from),
        tau_to=_readonly(tau_to),
        i_max_pu=_readonly(i_max_pu),
        p_load_mw=_readonly(per_bus("load", "p_mw", "scaling")),
        q_load_mvar=_readonly(per_bus("load", "q_mvar", "scaling")),
        q_shunt_mvar=_readonly(-per_bus("shunt", "q_mvar", "step")),
        gen_bus=_readonly(arr([g[0] for g in gens], dtype=int)),
        gen_kind=[g[1] for g in gens],
        gen_a_usd_per_mw2h=_readonly(arr([g[2].a for g in gens])),
        gen_b_usd_per_mwh=_readonly(arr([g[2].b for g in gens])),
        gen_c_usd_per_h=_readonly(arr([g[2].c for g in gens])),
        gen_p_min_mw=_readonly(arr([g[2].p_min_mw for g in gens])),
        gen_p_max_mw=_readonly(arr([g[2].p_max_mw for g in gens])),
        gen_q_min_mvar=_readonly(arr([-g[2].q_ratio * g[2].p_max_mw for g in gens])),
        gen_q_max_mvar=_readonly(arr([g[2].q_ratio * g[2].p_max_mw for g in gens])),
        gen_ef_t_per_mwh=_readonly(arr([g[2].ef for g in gens])),
        res_bus=_readonly(arr([r[0] for r in res], dtype=int)),
        res_kind=[r[1] for r in res],
        res_capacity_mw=_readonly(arr([r[3] for r in res], dtype=float)),
        res_cost_usd_per_mwh=_readonly(arr([r[2].cost for r in res])),
        res_ef_t_per_mwh=_readonly(arr([r[2].ef for r in res])),
        p_grid_max_mw=assets.p_grid_max_mw,
        voll_usd_per_mwh=assets.voll_usd_per_mwh,
        _net=lambda: net,
        _index=index,
    )
