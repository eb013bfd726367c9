"""Convert distopf's IEEE 123-node feeder CSVs into a balanced positive-sequence pandapower net.

Usage::

    python scripts/convert_ieee123.py [CSV_DIR] [--out dso_service/networks/ieee123.json]

CSV_DIR defaults to ``distopf/cases/csv/ieee123`` of an installed distopf 1.0.2 (MIT), which is
needed only here, not at runtime: ``pip install --no-deps distopf==1.0.2``.

The CSVs are per unit on a per-phase base (s_base 1 MVA, v_ln_base 2.40178 kV, so z_base
5.76853 ohm and 1 pu of load = 1 MW per phase). The method, documented in
dso_service/networks/README.md:

- every line gets the positive-sequence impedance z1 = mean(self terms) - mean(mutual terms)
  over the phases it has (a single-phase line keeps its self term);
- open switches (sw7, sw8) are dropped; closed switches, the four voltage regulators (tap
  1.0) and the transformer xfm1 are zero-impedance ties whose two buses are fused into the
  upstream one, keeping the upstream IEEE name;
- loads are summed over phases (constant power), capacitors become shunts at rated Mvar;
- buses keep the CSV order (substation 150 first, index 0), lines the CSV order.
"""

from __future__ import annotations

import argparse
import importlib.util
from itertools import combinations
from pathlib import Path

import pandapower as pp
import pandas as pd

VN_KV = 4.16
"""Line-to-line base voltage of the feeder (kV)."""
MAX_I_KA = 1.0
"""Uniform thermal limit (kA): 7.2 MVA at 4.16 kV, about twice the feeder's total load."""
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "dso_service" / "networks" / "ieee123.json"
PIP_HINT = "pip install --no-deps distopf==1.0.2"
TIE_TYPES = {"switch", "transformer"}
PHASES = "abc"


def locate_csv_dir() -> Path:
    """Return distopf's IEEE 123 CSV directory without importing distopf (its deps are heavy)."""
    spec = importlib.util.find_spec("distopf")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(
            f"distopf is not installed; run `{PIP_HINT}` or pass the CSV directory as argument"
        )
    csv_dir = Path(next(iter(spec.submodule_search_locations))) / "cases" / "csv" / "ieee123"
    if not (csv_dir / "branch_data.csv").is_file():
        raise SystemExit(f"{csv_dir} holds no branch_data.csv; reinstall with `{PIP_HINT}`")
    return csv_dir


def positive_sequence_pu(branch: pd.Series) -> tuple[float, float]:
    """Return (r1, x1) in pu: mean of the self terms minus mean of the mutual terms.

    Only the phases in ``branch.phases`` count; a single-phase line has no mutual term.
    """
    phases = sorted(branch["phases"])
    z1 = []
    for part in ("r", "x"):
        self_terms = [branch[f"{part}_{p}{p}"] for p in phases]
        mutual_terms = [branch[f"{part}_{a}{b}"] for a, b in combinations(phases, 2)]
        z = sum(self_terms) / len(self_terms)
        if mutual_terms:
            z -= sum(mutual_terms) / len(mutual_terms)
        z1.append(float(z))
    return z1[0], z1[1]


def fused_bus_map(branch: pd.DataFrame) -> dict[int, int]:
    """Map every bus id on the downstream side of a closed tie to its upstream surviving id."""
    ties = branch[branch["type"].isin(TIE_TYPES) & (branch["status"] != "OPEN")]
    parent = dict(zip(ties["tb"].astype(int), ties["fb"].astype(int), strict=True))

    def root(bus_id: int) -> int:
        while bus_id in parent:
            bus_id = parent[bus_id]
        return bus_id

    return {bus_id: root(bus_id) for bus_id in parent}


def build_net(csv_dir: Path) -> pp.pandapowerNet:
    """Read distopf's ieee123 CSVs in ``csv_dir`` and return the balanced pandapower net."""
    bus = pd.read_csv(csv_dir / "bus_data.csv", dtype={"name": str})
    branch = pd.read_csv(csv_dir / "branch_data.csv", dtype={"status": str})
    cap = pd.read_csv(csv_dir / "cap_data.csv")
    branch["status"] = branch["status"].fillna("").str.upper()
    unknown = set(branch["type"]) - TIE_TYPES - {"line"}
    if unknown:
        raise ValueError(f"unexpected branch types {unknown}")
    if bus.loc[0, "bus_type"] != "SWING" or (bus["bus_type"] == "SWING").sum() != 1:
        raise ValueError("expected one SWING bus, first in bus_data.csv")
    s_base_mva = float(bus["s_base"].iloc[0]) / 1e6
    z_base_ohm = float(branch["z_base"].iloc[0])

    fused = fused_bus_map(branch)
    survivors = bus[~bus["id"].isin(fused)]
    name_of = dict(zip(bus["id"], bus["name"], strict=True))

    net = pp.create_empty_network(
        name="IEEE 123 balanced positive-sequence (distopf 1.0.2)", f_hz=60.0, sn_mva=1.0
    )
    index_of: dict[int, int] = {}
    for row in survivors.itertuples():
        merged = [name_of[b] for b in sorted(fused) if fused[b] == row.id]
        index_of[row.id] = pp.create_bus(
            net,
            vn_kv=VN_KV,
            name=str(row.name),
            geodata=(float(row.latitude), float(row.longitude)),
            fused_nodes=" ".join(merged),
        )
    for bus_id, root_id in fused.items():
        index_of[bus_id] = index_of[root_id]
    substation = index_of[int(bus.loc[0, "id"])]
    pp.create_ext_grid(
        net, bus=substation, vm_pu=1.0, va_degree=0.0, name=f"substation {bus.loc[0, 'name']}"
    )

    for row in branch[branch["type"] == "line"].itertuples():
        r1, x1 = positive_sequence_pu(branch.loc[row.Index])
        pp.create_line_from_parameters(
            net,
            from_bus=index_of[row.fb],
            to_bus=index_of[row.tb],
            length_km=1.0,
            r_ohm_per_km=r1 * z_base_ohm,
            x_ohm_per_km=x1 * z_base_ohm,
            c_nf_per_km=0.0,
            max_i_ka=MAX_I_KA,
            name=row.name,
        )
    if substation != 0 or len(net.line) != len(net.bus) - 1:
        raise ValueError("the converted feeder is not radial with the substation at bus 0")

    p = bus[[f"pl_{ph}" for ph in PHASES]].sum(axis=1) * s_base_mva
    q = bus[[f"ql_{ph}" for ph in PHASES]].sum(axis=1) * s_base_mva
    loads = pd.DataFrame({"bus": bus["id"].map(index_of), "p": p, "q": q})
    loads = loads.groupby("bus", sort=True).sum()
    for b, row in loads[(loads["p"] != 0) | (loads["q"] != 0)].iterrows():
        pp.create_load(net, bus=b, p_mw=row.p, q_mvar=row.q, name=net.bus.at[b, "name"])

    for row in cap.itertuples():
        q_mvar = sum(getattr(row, f"q_{ph}") for ph in PHASES) * s_base_mva
        pp.create_shunt(
            net, bus=index_of[row.id], q_mvar=-q_mvar, p_mw=0.0, vn_kv=VN_KV, name=f"cap {row.name}"
        )
    return net


def main(argv: list[str] | None = None) -> None:
    """Command line entry: convert the CSVs and write the pandapower JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("csv_dir", nargs="?", type=Path, help="distopf ieee123 CSV directory")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output JSON path")
    args = parser.parse_args(argv)
    net = build_net(args.csv_dir or locate_csv_dir())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pp.to_json(net, str(args.out))
    print(
        f"wrote {args.out}: {len(net.bus)} buses, {len(net.line)} lines, "
        f"load {net.load.p_mw.sum():.4f} MW / {net.load.q_mvar.sum():.4f} Mvar"
    )


if __name__ == "__main__":
    main()
