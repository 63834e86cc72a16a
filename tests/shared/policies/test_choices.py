"""Per-device option latency bounds learned from samples (modec.policies.choices)."""

import math

import numpy as np
import pytest

from modec.emulation.devices import PROFILES
from modec.errors import ConfigError
from modec.learning.replay import ReplayBuffer
from modec.policies.choices import ChoiceFitter, ChoiceLatency
from modec.transitions import Column, TransitionSpec


def test_until_fitted_every_option_is_drawn_then_the_largest_that_fits_runs() -> None:
    table = ChoiceLatency(4)
    rng = np.random.default_rng(0)
    drawn = {table.choose("orin", 5.0, rng) for _ in range(200)}
    assert drawn == {0, 1, 2, 3}  # sampling phase: uniform over the options
    options = np.repeat(np.arange(4), 100)
    latency = 2.0 + 2.0 * options + np.tile(np.linspace(0, 1, 100), 4)  # option i: 2 + 2i .. 3 + 2i ms
    bounds = table.fit("orin", options, latency, quantile=0.9)
    assert bounds["option0_bound_ms"] == pytest.approx(2.9, abs=0.01)
    assert table.is_fitted("orin") and not table.is_fitted("nano")
    assert table.choose("orin", 7.0, rng) == 2  # 6.9 fits, 8.9 does not
    assert table.choose("orin", 100.0, rng) == 3
    assert table.choose("orin", 1.0, rng) == 0  # nothing fits: the cheapest
    assert table.choose("orin", math.inf, rng) == 3
    with pytest.raises(ConfigError, match="unknown device"):
        table.choose("tpu", 1.0, rng)


def test_an_option_without_samples_is_as_dear_as_the_next_one_up() -> None:
    table = ChoiceLatency(3)
    table.fit("nano", np.array([0, 2, 2]), np.array([1.0, 9.0, 9.0]), quantile=0.97)
    assert table.bound_ms[list(PROFILES).index("nano")].tolist() == pytest.approx([1.0, 9.0, 9.0])


def test_fitter_fits_each_device_from_its_own_latest_rows_and_refits() -> None:
    spec = TransitionSpec.of(3, 2, executed=[Column("width_option", "int8")])
    replay = ReplayBuffer(spec, capacity=1000, seed=0)
    table = ChoiceLatency(2)
    fitter = ChoiceFitter(table, "width_option", samples=100, quantile=0.97, refit_every=50)

    def add(device: str, n: int, slow: float) -> None:
        rows = spec.allocate(n, spec.replay)
        rows["device_id"][:] = list(PROFILES).index(device)
        rows["width_option"][:] = np.arange(n) % 2
        rows["base_ms"][:] = slow * (1 + rows["width_option"])
        replay.add(rows)

    add("orin", 60, 1.0)
    assert fitter.maintain(replay, {"orin": 60}) == {} and fitter.sampling() == ["orin 60/100"]
    add("nano", 100, 3.0)
    add("orin", 40, 1.0)
    figures = fitter.maintain(replay, {"orin": 100, "nano": 100})
    assert figures == {"orin_largest_bound_ms": pytest.approx(2.0), "nano_largest_bound_ms": pytest.approx(6.0)}
    add("orin", 50, 2.0)  # orin got slower: its refit reads its latest rows
    assert fitter.maintain(replay, {"orin": 150, "nano": 100}) == {"orin_largest_bound_ms": pytest.approx(4.0)}
    assert fitter.log["orin"]["fits"] == 2 and fitter.log["nano"]["fits"] == 1
    restored = ChoiceFitter(ChoiceLatency(2), "width_option", 100, 0.97, 50)
    restored.load_state_dict(fitter.state_dict())
    assert restored.log == fitter.log and restored.rows_seen == fitter.rows_seen


def test_a_refit_keeps_the_bounds_of_options_its_rows_no_longer_hold() -> None:
    table = ChoiceLatency(3)
    table.fit("orin", np.array([0, 1, 2]), np.array([1.0, 5.0, 9.0]), quantile=0.97)
    table.fit("orin", np.array([0, 0, 1]), np.array([1.5, 1.5, 6.0]), quantile=0.97)  # only the cheap ones ran
    assert table.bound_ms[list(PROFILES).index("orin")].tolist() == pytest.approx([1.5, 6.0, 9.0])
    assert table.choose("orin", 10.0, np.random.default_rng(0)) == 2


def test_a_dearer_option_is_never_bounded_below_a_cheaper_one() -> None:
    table = ChoiceLatency(3)
    spiky = np.array([2.0] * 30 + [30.0])  # option 1's samples hold a contention spike
    options = np.array([0] * 31 + [1] * 31 + [2] * 31)
    table.fit("orin", options, np.concatenate([np.full(31, 1.0), spiky, np.full(31, 6.0)]), quantile=0.99)
    bounds = table.bound_ms[list(PROFILES).index("orin")].tolist()
    assert bounds == sorted(bounds) and bounds[2] == bounds[1] > 6.0
    assert table.choose("orin", 7.0, np.random.default_rng(0)) == 0  # option 2 runs all of option 1 and more
