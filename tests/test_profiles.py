"""The DSO's packaged profile year: shapes, ranges, the fixed split, the version, a reproducible
build (of both files the build writes; the agents' meter data are tested in test_meters.py)."""

from __future__ import annotations

import importlib.util
from importlib.resources import files
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from deploy.scenario.meters import METERS_FILE
from dso_service.profiles import (
    DATA_FILE,
    DATASET_VERSION,
    HOURLY_FIELDS,
    N_DAYS,
    N_HOURS,
    Profiles,
    _validated,
    load_profiles,
)

BUILD_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "build_profiles.py"


@pytest.fixture(scope="module")
def profiles() -> Profiles:
    return load_profiles()


@pytest.fixture(scope="module")
def build_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("build_profiles", BUILD_SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PACKAGED = {
    "profiles": ("dso_service.data", DATA_FILE),
    "meters": ("deploy.scenario.data", METERS_FILE),
}
"""The two files one build writes: name -> (package, file)."""


def packaged_arrays(name: str = "profiles") -> dict[str, np.ndarray]:
    package, filename = PACKAGED[name]
    with (files(package) / filename).open("rb") as fh, np.load(fh) as npz:
        return {key: npz[key] for key in npz.files}


def test_version_matches_loader(profiles: Profiles) -> None:
    assert profiles.version == DATASET_VERSION
    assert load_profiles() is profiles, "load_profiles() must be cached"


def test_shapes_and_no_nan(profiles: Profiles) -> None:
    for name in HOURLY_FIELDS:
        series = getattr(profiles, name)
        assert series.shape == (N_HOURS,), name
        assert np.isfinite(series).all(), name


def test_per_unit_ranges(profiles: Profiles) -> None:
    assert profiles.load_shape.max() == pytest.approx(1.0)
    assert 0.1 < profiles.load_shape.min() < profiles.load_shape.mean() < 0.8
    for name in ("pv", "wind"):
        series = getattr(profiles, name)
        assert series.min() >= 0.0 and series.max() <= 1.0, name
    assert profiles.pv.reshape(N_DAYS, 24)[:, [0, 1, 2, 22, 23]].max() == 0.0, "PV at night"
    assert 0.05 < profiles.pv.mean() < 0.15 and 0.15 < profiles.wind.mean() < 0.4


def test_price_and_carbon_magnitudes(profiles: Profiles) -> None:
    price = profiles.price_usd_per_mwh
    assert price.min() >= 5.0, "prices are floored at 5 $/MWh"
    assert 40.0 < np.median(price) < 70.0
    assert np.mean((price >= 20.0) & (price <= 150.0)) > 0.9
    assert np.mean(price > 90.0) > 0.01, "gas (90 $/MWh) must sometimes beat the grid"
    ci = profiles.grid_ci_t_per_mwh
    assert ci.min() > 0.1 and ci.max() < 0.9
    assert np.mean((ci >= 0.3) & (ci <= 0.8)) > 0.85
    assert np.corrcoef(price, ci)[0, 1] > 0.3, "expensive hours run on fossil plants"


def test_split_is_fixed_disjoint_and_covering(profiles: Profiles) -> None:
    train, test = profiles.train_days, profiles.test_days
    assert np.intersect1d(train, test).size == 0
    np.testing.assert_array_equal(np.union1d(train, test), np.arange(N_DAYS))
    assert len(test) == 52
    np.testing.assert_array_equal(test[:8], [0, 8, 16, 24, 32, 40, 48, 49])
    assert test[-1] == 359 and 364 in train
    assert np.bincount(test % 7).min() >= 7, "test days rotate through the weekdays"


def test_day_slices_rows(profiles: Profiles) -> None:
    np.testing.assert_array_equal(profiles.day("pv", 180), profiles.pv[180 * 24 : 181 * 24])
    assert profiles.day("wind", 364).shape == (24,)
    with pytest.raises(KeyError):
        profiles.day("train_days", 0)
    with pytest.raises(IndexError):
        profiles.day("pv", N_DAYS)


def test_arrays_are_read_only(profiles: Profiles) -> None:
    with pytest.raises(ValueError):
        profiles.day("load_shape", 0)[0] = 2.0


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("version", np.array("0.9.0"), "version"),
        ("price_usd_per_mwh", np.full(N_HOURS, np.nan), "non-finite"),
        ("pv", np.full(N_HOURS, 1.5), r"leaves \[0, 1\]"),
        ("wind", np.zeros((N_HOURS, 5)), "shape"),
        ("test_days", np.arange(0, N_DAYS, 7)[1:], "disjoint"),
    ],
)
def test_loader_rejects_a_damaged_file(name: str, value: np.ndarray, message: str) -> None:
    arrays = packaged_arrays() | {name: value}
    with pytest.raises(ValueError, match=message):
        _validated(arrays)


@pytest.mark.parametrize("name", list(PACKAGED))
def test_writer_is_byte_reproducible(build_script: ModuleType, tmp_path: Path, name: str) -> None:
    """Rewriting the packaged arrays gives the packaged file byte for byte."""
    out = tmp_path / f"{name}.npz"
    build_script.write_npz(out, packaged_arrays(name))
    package, filename = PACKAGED[name]
    assert out.read_bytes() == (files(package) / filename).read_bytes()


def test_build_reproduces_packaged_file(build_script: ModuleType) -> None:
    missing = [
        name for name in build_script.BUILD_REQUIREMENTS if importlib.util.find_spec(name) is None
    ]
    if missing:
        pytest.skip(f"build-time packages {missing} not installed ({build_script.PIP_HINT})")
    rebuilt = build_script.build()
    assert rebuilt.keys() == PACKAGED.keys()
    for name in PACKAGED:
        packaged = packaged_arrays(name)
        assert list(rebuilt[name]) == list(packaged), name  # same keys, same order
        for key, array in packaged.items():
            np.testing.assert_array_equal(rebuilt[name][key], array, err_msg=f"{name}: {key}")
