"""``lcdm simulate --validate-every K``: deterministic runs on the validation days of the
training year after every K-th training episode, in the metrics rows and the history, and
without any effect on the training."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.experiments.simulate import due, simulate
from dso_service.days import split_days
from dso_service.profiles import load_profiles

pytestmark = pytest.mark.usefixtures("one_thread")


def test_validation_days_are_training_days_never_test_days() -> None:
    days = split_days("validation")
    profiles = load_profiles()
    assert len(days) == 52 and len(np.unique(days)) == 52
    assert set(days) <= set(profiles.train_days)
    assert not set(days) & set(profiles.test_days)


def test_due_every_kth_episode() -> None:
    assert [k for k in range(25) if due(k, 10)] == [9, 19]
    assert not any(due(k, 0) for k in range(25))


def test_validation_is_logged_and_changes_nothing_of_the_training() -> None:
    plain = simulate("ieee33", "cmacpo", 2, 1, 3, {}, evaluate=False)["history"]
    validated = simulate("ieee33", "cmacpo", 2, 1, 3, {}, evaluate=False, validate_every=2)
    history = validated["history"]
    assert [h["team_return"] for h in history] == [h["team_return"] for h in plain]
    assert [h["agent_emission"] for h in history] == [h["agent_emission"] for h in plain]
    assert plain[1]["validation"] is None and history[0]["validation"] is None
    val = history[1]["validation"]
    rows = history[1]["metrics"]
    assert val["return"] == pytest.approx(sum(r["val_return"] for r in rows), rel=1e-12)
    assert val["emission"] == pytest.approx(sum(r["val_cost"] for r in rows), rel=1e-12)
    assert all(math.isnan(r["val_return"]) for r in history[0]["metrics"])
    for before, after in zip(plain[1]["metrics"], rows, strict=True):  # all but val_*
        same = {k: v for k, v in after.items() if not k.startswith("val_")}
        assert same == pytest.approx({k: v for k, v in before.items() if k in same}, nan_ok=True)
