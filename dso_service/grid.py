"""The distribution network and its assets as arrays: what the OPF (8)-(18) and the carbon flow
(19)-(26) need, read from pandapower (network) and an asset TOML per network (Section IV,
Table I, and the values the paper omits, each documented in the TOML).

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
from dso_service.assets import AssetFile, load_assets
from dso_service.network_names import NetworkName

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
        return self._index[name]

    def to_pandapower(self) -> pp.pandapowerNet:
        """A fresh pandapower net of the network alone: buses in this order (index = position),
        the external grid at bus 0 at ``v_sub_pu``, lines (``max_i_ka`` = the OPF's limit) and
        transformers; no loads, generators or shunts."""
        return copy.deepcopy(self._net())


def _network(name: NetworkName) -> pp.pandapowerNet:
    import pandapower as pp
    import pandapower.networks as pn

    if name == "ieee33":
        net = pn.case33bw()  # its five tie lines are out of service; _bare drops them
        net.bus["name"] = [str(i) for i in net.bus.index]
        return net
    path = resources.files("dso_service") / "networks" / f"{name}.json"
    return pp.from_json(str(path))


def _bare(net: pp.pandapowerNet, line_max_i_ka: float) -> pp.pandapowerNet:
    """The network alone, buses re-indexed 0..n-1 with the external grid's bus first."""
    from pandapower.toolbox import reindex_buses

    net = copy.deepcopy(net)
    for table in ("load", "sgen", "gen", "shunt", "storage", "ward", "xward", "poly_cost"):
        if table in net:
            net[table] = net[table].iloc[0:0]
    for table in ("line", "trafo"):
        net[table] = net[table][net[table].in_service]
    if len(net.ext_grid) != 1:
        raise ValueError(f"expected one external grid, got {len(net.ext_grid)}")
    sub = net.ext_grid.bus.iloc[0]
    order = [sub, *[b for b in net.bus.index if b != sub]]
    reindex_buses(net, {old: new for new, old in enumerate(order)})
    net.bus = net.bus.sort_index()
    net.line["max_i_ka"] = line_max_i_ka
    net.line["max_loading_percent"] = 100.0
    return net


def _orient(n_bus: int, ends: np.ndarray) -> np.ndarray:
    """Breadth-first from bus 0; returns, per branch, True when its stored (from, to) already
    points away from the substation. Raises unless the network is a connected tree."""
    if len(ends) != n_bus - 1:
        raise ValueError(f"not radial: {len(ends)} branches for {n_bus} buses")
    adj: list[list[int]] = [[] for _ in range(n_bus)]
    for k, (f, t) in enumerate(ends):
        adj[f].append(k)
        adj[t].append(k)
    forward = np.zeros(len(ends), dtype=bool)
    seen = np.zeros(n_bus, dtype=bool)
    seen[0] = True
    queue = [0]
    while queue:
        u = queue.pop(0)
        for k in adj[u]:
            f, t = ends[k]
            w = t if f == u else f
            if not seen[w]:
                seen[w] = True
                forward[k] = f == u
                queue.append(w)
    if not seen.all():
        raise ValueError("network is not connected")
    return forward


@cache
def load_grid(name: NetworkName) -> Grid:
    """The network ``name`` with its assets (cached; a Grid is immutable).

    Built from pandapower once per machine and kept in ``grid_cache_dir()`` under a key of
    everything it is derived from (pandapower's version, the network and asset files, this
    module's and the asset schema's source), so a DSO starts without loading pandapower (3-4 s
    of CPU a start) and any change to those inputs builds it again."""
    path = grid_cache_dir() / f"{name}-{_inputs_digest(name)}.npz"
    if path.exists():
        return _read_grid(path, name)
    grid = build_grid(name, _network(name), load_assets(name))
    atomic_write_bytes(path, _grid_bytes(grid))
    return grid


def grid_cache_dir() -> Path:
    """``$LCDM_CACHE_DIR``, else ``$XDG_CACHE_HOME/lcdm``, else ``~/.cache/lcdm``."""
    if d := os.environ.get("LCDM_CACHE_DIR"):
        return Path(d)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lcdm"


def _inputs_digest(name: NetworkName) -> str:
    package = resources.files("dso_service")
    inputs = [
        metadata.version("pandapower").encode(),
        (package / "assets" / f"{name}.toml").read_bytes(),
        Path(__file__).read_bytes(),
        (package / "assets.py").read_bytes(),
    ]
    if name != "ieee33":  # ieee33 is pandapower's case33bw: its version covers it
        inputs.append((package / "networks" / f"{name}.json").read_bytes())
    return hashlib.sha256(b"\0".join(inputs)).hexdigest()[:16]


_ARRAYS = [f.name for f in fields(Grid) if not f.name.startswith("_")]


def _grid_bytes(grid: Grid) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=False, **{k: np.asarray(getattr(grid, k)) for k in _ARRAYS})
    return buf.getvalue()


def _read_grid(path: Path, name: NetworkName) -> Grid:
    """The Grid ``_grid_bytes`` wrote; ``to_pandapower`` builds its net when first asked."""
    kinds = {f.name: f.type for f in fields(Grid)}  # annotations as written (strings)
    read: dict[str, Callable[[np.ndarray], Any]] = {"list[str]": lambda v: [str(x) for x in v]}
    read |= {"float": float, "str": str, "np.ndarray": _readonly}
    with np.load(path, allow_pickle=False) as z:
        values = {k: read[kinds[k]](z[k]) for k in _ARRAYS}
    line_max_i_ka = load_assets(name).line_max_i_ka
    return Grid(
        **values,
        _net=cache(lambda: _bare(_network(name), line_max_i_ka)),
        _index={b: i for i, b in enumerate(values["bus_names"])},
    )


def build_grid(name: str, raw: pp.pandapowerNet, assets: AssetFile) -> Grid:
    """A Grid from a radial pandapower net (buses named in ``bus.name``, one external grid,
    loads and shunts summed per bus) and its assets."""
    from pandapower.converter.pypower import to_ppc
    from pandapower.pypower import idx_brch, idx_bus

    net = _bare(raw, assets.line_max_i_ka)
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
    nonzero = [k for k in extra if k in ppc] + (["shift"] if np.any(br[:, idx_brch.SHIFT]) else [])
    if nonzero:
        raise ValueError(f"{name}: branch {', '.join(nonzero)} nonzero; not modelled")
    f = br[:, idx_brch.F_BUS].real.astype(int)
    t = br[:, idx_brch.T_BUS].real.astype(int)
    tap = br[:, idx_brch.TAP].real
    tap = np.where(tap == 0, 1.0, tap)
    forward = _orient(n_bus, np.stack([f, t], axis=1))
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
    i_max_pu[:n_l] = assets.line_max_i_ka * net.line.parallel.to_numpy() / i_base_line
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
            df = raw[table][raw[table].in_service]
            pos = [index[str(raw.bus.name.at[b])] for b in df.bus]
            np.add.at(out, pos, df[col].to_numpy() * df[factor].to_numpy())
        return out

    if "shunt" in raw and np.any(raw.shunt.p_mw[raw.shunt.in_service] != 0):
        raise ValueError(f"{name}: shunt conductance (p_mw) is not modelled")
    unknown = {u.bus for u in (*assets.gen, *assets.res)} - set(index)
    if unknown:
        raise ValueError(f"{name}: asset buses {sorted(unknown)} are not in the network")
    gens = [(index[u.bus], u.kind, assets.gen_kind[u.kind]) for u in assets.gen]
    res = [(index[u.bus], u.kind, assets.res_kind[u.kind], u.capacity_mw) for u in assets.res]
    if any(c is None for *_, c in res):
        raise ValueError(f"{name}: every renewable unit needs capacity_mw")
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
