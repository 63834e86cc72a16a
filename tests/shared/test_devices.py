"""Tests for modec.devices: the calibrated latency charge, jitter, profiles and the deadline rule."""

from __future__ import annotations

import numpy as np
import pytest

from modec.devices import (
    COMPONENTS,
    ORIN_UNIT_MS,
    ExecutionTrace,
    Jitter,
    LatencyBreakdown,
    apply_deadline,
    get_profile,
)
from modec.errors import ConfigError
from modec.policies.networks import ModularNetConfig
from modec.policies.static import full_network_units

FULL = full_network_units(ModularNetConfig())
FIXED = {"overhead": 1, "state_encoder": 1, "task_encoder": 1, "routing": 1, "actor_head": 1}
NO_JITTER = Jitter(sigma=0.0, spike_probability=0.0)


def _quiet(name: str):
    """The profile with jitter off, so charges equal the nominal cost table."""
    from dataclasses import replace

    return replace(get_profile(name), jitter=NO_JITTER)


def _modules(per_layer: dict[int, int]) -> dict[str, int]:
    return {f"module.l{layer}": n for layer, n in per_layer.items() if n}


def _trace(units: dict[str, dict[str, int]], wall_ms: dict[str, float] | None = None) -> ExecutionTrace:
    return ExecutionTrace(units=units, wall_ms=wall_ms or {})


# --- calibration -------------------------------------------------------------------------------


def test_full_network_units_are_the_whole_4x4_network() -> None:
    assert FULL == {"base": {**FIXED, "module.l1": 4, "module.l2": 4, "module.l3": 4, "module.l4": 4}}


def test_orin_full_network_is_12_ms_nominal() -> None:
    assert get_profile("orin").nominal_ms(FULL) == pytest.approx(12.0, abs=1e-9)
    assert _quiet("orin").charge(_trace(FULL), np.random.default_rng(0)).total_ms == pytest.approx(12.0)


@pytest.mark.parametrize(("name", "factor"), [("orin", 1.0), ("xavier", 1.5), ("nano", 3.0)])
def test_device_factors(name: str, factor: float) -> None:
    profile = get_profile(name)
    assert profile.factor == factor and not profile.measured and profile.reason
    assert profile.nominal_ms(FULL) == pytest.approx(12.0 * factor)
    for unit, ms in ORIN_UNIT_MS.items():
        assert profile.unit_cost_ms(unit) == pytest.approx(ms * factor)


def test_table_a12_selection_and_adapter() -> None:
    orin = get_profile("orin")
    assert orin.unit_cost_ms("selection_network") == pytest.approx(2.45)
    assert orin.unit_cost_ms("device_adapter") == pytest.approx(0.50)


def test_table_a12_base_network_at_8_ms_buys_the_fixed_part_and_about_5_modules() -> None:
    orin = get_profile("orin")
    fixed = orin.nominal_ms({"base": FIXED})
    assert fixed == pytest.approx(2.2)
    one_per_layer = orin.nominal_ms({"base": {**FIXED, **_modules({1: 1, 2: 1, 3: 1, 4: 1})}})
    assert one_per_layer <= 4.91  # the smallest valid network (4 modules) fits
    # the cheapest 6-module network does not; at the average module cost 4.91 ms buys ~4.4
    cheapest_six = orin.nominal_ms({"base": {**FIXED, **_modules({1: 1, 2: 1, 3: 1, 4: 3})}})
    assert cheapest_six > 4.91
    average_module = (orin.nominal_ms(FULL) - fixed) / 16
    assert 4 <= (4.91 - fixed) / average_module <= 5


def test_table_a12_at_16_ms_is_the_full_network_less_a_module() -> None:
    # A.12 tops out at 11.64 ms at a 16 ms constraint: all but the cheapest module
    fifteen = {"base": {**FIXED, **_modules({1: 4, 2: 4, 3: 4, 4: 3})}}
    assert get_profile("orin").nominal_ms(fifteen) == pytest.approx(11.64, abs=0.01)


def test_module_costs_fall_with_depth() -> None:
    costs = [ORIN_UNIT_MS[f"module.l{i}"] for i in (1, 2, 3, 4)]
    assert costs == sorted(costs, reverse=True)
    assert sum(costs) * 4 == pytest.approx(9.8)


# --- the charge --------------------------------------------------------------------------------


def test_charge_counts_only_executed_units_per_component() -> None:
    orin = _quiet("orin")
    rng = np.random.default_rng(0)
    units = {
        "encoder": {"pixel_encoder": 1},
        "selection": {"selection_network": 1},
        "adapter": {"device_adapter": 1},
        "base": {**FIXED, **_modules({1: 2, 2: 1, 3: 1, 4: 1})},
    }
    charged = orin.charge(_trace(units), rng)
    assert charged.encoder_ms == pytest.approx(1.40)
    assert charged.selection_ms == pytest.approx(2.45)
    assert charged.adapter_ms == pytest.approx(0.50)
    assert charged.base_ms == pytest.approx(2.2 + 2 * 0.995 + 0.648 + 0.451 + 0.356)
    parts = charged.encoder_ms + charged.selection_ms + charged.adapter_ms + charged.base_ms
    assert charged.total_ms == pytest.approx(parts)
    assert charged.as_dict() == {
        "encoder": charged.encoder_ms,
        "selection": charged.selection_ms,
        "adapter": charged.adapter_ms,
        "base": charged.base_ms,
        "total": charged.total_ms,
    }
    # a component that ran nothing costs nothing
    only_base = orin.charge(_trace({"base": FULL["base"]}), rng)
    assert (only_base.encoder_ms, only_base.selection_ms, only_base.adapter_ms) == (0.0, 0.0, 0.0)


def test_fewer_modules_cost_less() -> None:
    orin = get_profile("orin")
    latencies = []
    for k in (1, 2, 3, 4):
        units = {"base": {**FIXED, **_modules({1: k, 2: k, 3: k, 4: k})}}
        # same seed each time: the same jitter factor, so only the units differ
        latencies.append(orin.charge(_trace(units), np.random.default_rng(5)).total_ms)
    assert latencies == sorted(latencies) and len(set(latencies)) == 4


def test_jitter_is_one_factor_over_all_components() -> None:
    units = {"selection": {"selection_network": 1}, "base": FULL["base"]}
    noisy = get_profile("orin").charge(_trace(units), np.random.default_rng(11))
    factor = noisy.selection_ms / 2.45
    assert factor != 1.0
    assert noisy.base_ms == pytest.approx(12.0 * factor)


def test_charge_is_seeded() -> None:
    orin = get_profile("orin")

    def run(seed: int) -> list[float]:
        rng = np.random.default_rng(seed)
        return [orin.charge(_trace(FULL), rng).total_ms for _ in range(200)]

    assert run(1) == run(1)
    assert run(1) != run(2)
    assert len(set(run(1))) == 200  # every decision gets its own noise


def test_jitter_median_near_one_with_heavy_tailed_spikes() -> None:
    jitter = get_profile("orin").jitter
    rng = np.random.default_rng(0)
    factors = np.array([jitter.factor(rng) for _ in range(20_000)])
    p50, p99, p999 = np.percentile(factors, [50, 99, 99.9])
    assert p50 == pytest.approx(1.0, abs=0.01)
    assert factors.min() > 0.8  # log-normal body with sigma 0.04
    assert p999 > 1.3 * p50  # spikes: the far tail is well above the body
    assert factors.max() > 1.6
    assert np.mean(factors > 1.2) == pytest.approx(jitter.spike_probability, abs=0.004)
    assert p999 - p99 > 0.1


def test_nano_jitter_is_noisier() -> None:
    assert get_profile("nano").jitter.sigma > get_profile("orin").jitter.sigma
    assert get_profile("nano").jitter.spike_probability > get_profile("orin").jitter.spike_probability


def test_host_profile_returns_the_measured_wall_time_exactly() -> None:
    host = get_profile("host")
    assert host.measured
    wall = {"encoder": 0.123, "base": 0.4567, "selection": 0.01}
    rng = np.random.default_rng(0)
    charged = host.charge(_trace(FULL, wall), rng)
    assert charged == LatencyBreakdown(encoder_ms=0.123, selection_ms=0.01, adapter_ms=0.0, base_ms=0.4567)
    # units are ignored and nothing is random
    assert host.charge(_trace({"base": {"no-such-unit": 3}}, wall), rng) == charged


def test_unknown_unit_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="module.l9"):
        get_profile("orin").charge(_trace({"base": {"module.l9": 1}}), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="warp_drive"):
        get_profile("xavier").unit_cost_ms("warp_drive")


def test_unknown_device_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="tpu") as info:
        get_profile("tpu")
    assert "orin" in str(info.value)


def test_components_are_in_running_order() -> None:
    assert COMPONENTS == ("encoder", "selection", "adapter", "base")


# --- the deadline rule -------------------------------------------------------------------------


def test_a_miss_holds_the_previous_action_object() -> None:
    action, previous = np.array([0.5, -0.5, 0.1, 0.9], np.float32), np.zeros(4, np.float32)
    executed, missed = apply_deadline(action, previous, latency_ms=12.5, constraint_ms=12.0)
    assert missed is True and executed is previous


def test_in_time_executes_the_new_action_object() -> None:
    action, previous = np.ones(4, np.float32), np.zeros(4, np.float32)
    executed, missed = apply_deadline(action, previous, latency_ms=11.9, constraint_ms=12.0)
    assert missed is False and executed is action


def test_latency_equal_to_the_constraint_is_not_a_miss() -> None:
    action, previous = np.ones(4, np.float32), np.zeros(4, np.float32)
    executed, missed = apply_deadline(action, previous, latency_ms=12.0, constraint_ms=12.0)
    assert missed is False and executed is action
    _, missed = apply_deadline(action, previous, latency_ms=float(np.nextafter(12.0, 13.0)), constraint_ms=12.0)
    assert missed is True
