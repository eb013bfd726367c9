"""The agents' meter data: deploy's own file, per-unit series, and the privacy split at the data
level (the DSO's loaded data and every file under dso_service/ hold none of the series)."""

from __future__ import annotations

import csv
import json
from dataclasses import fields
from functools import cache
from pathlib import Path

import numpy as np
import pytest

import dso_service
from deploy.scenario.meters import N_AGENT_SERIES, load_meters, validated_meters
from deploy.scenario.model import load_scenario
from dso_service.profiles import N_DAYS, N_HOURS, load_profiles

DSO_DIR = Path(dso_service.__file__).resolve().parent


def test_meter_series_are_per_unit_and_distinct() -> None:
    meters = load_meters()
    assert meters.agent_load.shape == (N_HOURS, N_AGENT_SERIES)
    np.testing.assert_allclose(meters.agent_load.max(axis=0), 1.0)
    assert meters.agent_load.min() >= 0.0
    assert len(set(meters.agent_profiles)) == N_AGENT_SERIES, "agents must differ"
    corr = np.corrcoef(meters.agent_load.T)
    assert corr[~np.eye(N_AGENT_SERIES, dtype=bool)].max() < 0.95


def test_an_agent_gets_its_own_column_in_mw() -> None:
    agent = load_scenario("ieee33").agents[2]
    uc = agent.meter_mw()
    assert uc.shape == (N_DAYS, 24)
    column = load_meters().agent_load[:, agent.profile]
    np.testing.assert_array_equal(uc.reshape(-1), column * agent.p_uc_mw)


def test_loader_rejects_a_damaged_file() -> None:
    meters = load_meters()
    arrays = {
        "version": np.array(meters.version),
        "agent_load": np.asarray(meters.agent_load),
        "agent_profiles": np.array(meters.agent_profiles),
        "sources": np.array(meters.sources),
    }
    with pytest.raises(ValueError, match="shape"):
        validated_meters(arrays | {"agent_load": np.zeros((N_HOURS, 5))})
    with pytest.raises(ValueError, match=r"leaves \[0, 1\]"):
        validated_meters(arrays | {"agent_load": np.full((N_HOURS, N_AGENT_SERIES), 2.0)})
    with pytest.raises(ValueError, match="version"):
        validated_meters(arrays | {"version": np.array("0.0.1")})


@cache
def _agent_days() -> np.ndarray:
    """Every day of every agent series, centred and of unit norm: [10 x 365, 24]."""
    days = load_meters().agent_load.T.reshape(-1, 24)
    days = days - days.mean(axis=1, keepdims=True)
    return days / np.linalg.norm(days, axis=1, keepdims=True)


def _holds_a_series(values: np.ndarray) -> bool:
    """Whether the flat array ``values`` holds any whole day of any agent series, at any
    offset, up to scale and offset (so an agent's MW series counts too). Any copy of 48 or
    more consecutive hours of a series holds a whole day of it."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size < 24:
        return False
    windows = np.lib.stride_tricks.sliding_window_view(values, 24)
    windows = windows - windows.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(windows, axis=1)
    windows = windows[norm > 1e-9] / norm[norm > 1e-9, None]  # constant windows hold no day
    for block in range(0, len(windows), 2048):
        if (windows[block : block + 2048] @ _agent_days().T > 1.0 - 1e-9).any():
            return True
    return False


def _numeric_arrays(path: Path) -> list[np.ndarray]:
    """Every numeric array a data file holds: npz arrays (each row and column of a 2-D one),
    JSON number lists at any depth, CSV columns."""
    out: list[np.ndarray] = []
    if path.suffix == ".npz":
        with np.load(path) as npz:
            for key in npz.files:
                a = npz[key]
                if np.issubdtype(a.dtype, np.number):
                    out += [a.reshape(-1)] if a.ndim < 2 else [*a.reshape(a.shape[0], -1).T]
    elif path.suffix == ".json":
        stack = [json.loads(path.read_text())]
        while stack:
            node = stack.pop()
            if isinstance(node, dict):
                stack += node.values()
            elif isinstance(node, list):
                nums = [x for x in node if isinstance(x, int | float) and not isinstance(x, bool)]
                if nums:
                    out.append(np.array(nums, dtype=float))
                stack += [x for x in node if isinstance(x, dict | list)]
    elif path.suffix == ".csv":
        with path.open() as fh:
            rows = list(csv.reader(fh))
        for col in zip(*rows, strict=False):
            try:
                out.append(np.array([float(x) for x in col[1:]]))
            except ValueError:
                continue
    return out


def test_the_dsos_loaded_data_hold_no_agent_series() -> None:
    profiles = load_profiles()
    assert not {"agent_load", "agent_profiles"} & {f.name for f in fields(profiles)}
    for f in fields(profiles):
        value = getattr(profiles, f.name)
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            assert not _holds_a_series(value), f.name


def test_no_file_under_dso_service_holds_an_agent_series() -> None:
    data_files = [
        p for p in DSO_DIR.rglob("*") if p.suffix in (".npz", ".json", ".csv") and p.is_file()
    ]
    assert any(p.suffix == ".npz" for p in data_files), "the DSO's profile file must be found"
    for path in data_files:
        for array in _numeric_arrays(path):
            assert not _holds_a_series(array), path.relative_to(DSO_DIR)


def test_the_check_finds_a_series_where_there_is_one(tmp_path: Path) -> None:
    """The detector is not vacuous: a scaled slice of an agent's series, as the old
    profiles.npz held, is found."""
    series = load_meters().agent_load[:, 3]
    leaked = np.concatenate([np.zeros(5), 0.17 * series[24 * 40 : 24 * 43]])
    assert _holds_a_series(leaked)
    assert not _holds_a_series(load_profiles().load_shape)
