"""Tests for modec.emulation.devices: the calibrated latency charge, jitter, profiles and the deadline rule."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from modec.emulation.costs import catalog
from modec.emulation.devices import (
    A12_ADAPTER_MS,
    A12_SELECTION_MS,
    COMPONENTS,
    ExecutionTrace,
    Jitter,
    LatencyBreakdown,
    apply_deadline,
    get_profile,
    orin_cost_model,
)
from modec.emulation.twins import adapter_unit, full_network_units, modular_base_units, selector_unit
from modec.errors import ConfigError
from modec.topology import ModularNetConfig

CONFIG = ModularNetConfig()
CATALOG = catalog([*modular_base_units(CONFIG, 10, 4).values(), selector_unit(CONFIG), adapter_unit()])
FULL = full_network_units(CONFIG)
FIXED = {"overhead": 1, "state_encoder": 1, "task_encoder": 1, "routing": 1, "actor_head": 1}
NO_JITTER = Jitter(sigma=0.0, spike_probability=0.0)
TABLE_A12 = {8: 4.91, 10: 6.93, 12: 8.84, 14: 10.80, 16: 11.64}  # constraint -> base network (ms), Orin


def _quiet(name: str):
    """The profile with jitter off, so charges equal the nominal costs."""
    from dataclasses import replace

    return replace(get_profile(name), jitter=NO_JITTER)


def _modules(per_layer: dict[int, int]) -> dict[str, int]:
    return {f"module.l{layer}": n for layer, n in per_layer.items() if n}


def _trace(
    units: dict[str, dict[str, int]], wall_ms: dict[str, float] | None = None, units_of=CATALOG
) -> ExecutionTrace:
    return ExecutionTrace(units=units, wall_ms=wall_ms or {}, catalog=units_of)


def _base(per_layer: tuple[int, ...]) -> dict[str, dict[str, int]]:
    return {"base": {**FIXED, **_modules(dict(enumerate(per_layer, 1)))}}


# --- calibration: the seed's pixel network on Orin, Table A.12 --------------------------------------


def test_full_network_units_are_the_whole_4x4_network() -> None:
    assert FULL == {"base": {**FIXED, "module.l1": 4, "module.l2": 4, "module.l3": 4, "module.l4": 4}}


def test_the_full_base_network_is_a12s_16_ms_row_on_orin() -> None:
    assert get_profile("orin").nominal_ms(FULL, CATALOG) == pytest.approx(11.64, abs=1e-9)
    assert _quiet("orin").charge(_trace(FULL), np.random.default_rng(0)).total_ms == pytest.approx(11.64)


@pytest.mark.parametrize(("name", "factor"), [("orin", 1.0), ("xavier", 1.5), ("nano", 3.0)])
def test_device_factors(name: str, factor: float) -> None:
    profile = get_profile(name)
    assert profile.factor == factor and not profile.measured and profile.reason
    assert profile.nominal_ms(FULL, CATALOG) == pytest.approx(11.64 * factor)
    for unit in CATALOG:
        assert profile.unit_cost_ms(unit, CATALOG) == pytest.approx(
            get_profile("orin").unit_cost_ms(unit, CATALOG) * factor
        )


def test_selection_and_adapter_cost_a12s_columns_from_their_own_shapes() -> None:
    orin = get_profile("orin")
    assert orin.unit_cost_ms("selection_network", CATALOG) == pytest.approx(A12_SELECTION_MS)
    assert orin.unit_cost_ms("device_adapter", CATALOG) == pytest.approx(A12_ADAPTER_MS)
    # the selector's arithmetic is a small part of it: the rest is waiting for its mask on the host
    model = orin_cost_model()
    assert model.readback_ms > 10 * selector_unit(CONFIG).macs * model.ms_per_mmac / 1e6


@pytest.mark.parametrize("constraint", sorted(TABLE_A12))
def test_the_most_expensive_module_set_that_fits_each_a12_row_is_its_base_column(constraint: int) -> None:
    orin = get_profile("orin")
    budget = constraint - orin.unit_cost_ms("selection_network", CATALOG) - orin.unit_cost_ms("device_adapter", CATALOG)
    costs = [orin.nominal_ms(_base(ks), CATALOG) for ks in itertools.product(range(1, 5), repeat=4)]
    best = max(c for c in costs if c <= budget)
    assert best == pytest.approx(TABLE_A12[constraint], abs=0.2)


def test_at_8_ms_the_base_keeps_one_expensive_module_and_fills_up_with_deep_ones() -> None:
    orin = get_profile("orin")
    budget = 8 - A12_SELECTION_MS - A12_ADAPTER_MS
    assert orin.nominal_ms({"base": FIXED}, CATALOG) == pytest.approx(1.02, abs=0.01)
    assert orin.nominal_ms(_base((1, 1, 1, 1)), CATALOG) == pytest.approx(3.68, abs=0.01)  # fits with room
    fitting = [ks for ks in itertools.product(range(1, 5), repeat=4) if orin.nominal_ms(_base(ks), CATALOG) <= budget]
    best = max(fitting, key=lambda ks: orin.nominal_ms(_base(ks), CATALOG))
    assert best == (1, 1, 3, 4) and orin.nominal_ms(_base(best), CATALOG) == pytest.approx(5.00, abs=0.01)
    assert not any(ks[0] > 1 and ks[1] > 1 for ks in fitting)  # layers 1 and 2 cannot both grow


def test_module_costs_follow_their_arithmetic() -> None:
    orin = get_profile("orin")
    costs = [orin.unit_cost_ms(f"module.l{i}", CATALOG) for i in (1, 2, 3, 4)]
    assert costs == sorted(costs, reverse=True)  # each layer halves the map, the channels double at most
    convs = [next(op for op in CATALOG[f"module.l{i}"].ops if op.kind == "conv") for i in (1, 2, 3, 4)]
    assert convs[0].macs == 16 * 16 * 128 * 64 * 9 and convs[3].macs == 2 * 2 * 256 * 256 * 9
    assert [op.shape for op in convs] == [
        "conv 3x3/1 64->128 @16x16",
        "conv 3x3/1 128->128 @8x8",
        "conv 3x3/1 128->256 @4x4",
        "conv 3x3/1 256->256 @2x2",
    ]


@pytest.mark.parametrize(
    "changes",
    [
        {"widths": (16, 16, 32, 32)},
        {"widths": (512, 512, 512, 512)},
        {"image_size": 128},
        {"layers": 3, "widths": (128, 128, 256)},
    ],
)
def test_the_charge_follows_the_network_that_runs(changes: dict) -> None:
    orin = get_profile("orin")
    other = ModularNetConfig(**changes)
    units = modular_base_units(other, 10, 4)
    charged = orin.nominal_ms(full_network_units(other), units)
    assert charged != pytest.approx(11.64, abs=0.05)
    reference_macs = sum(u.macs * n for u, n in ((CATALOG[k], v) for k, v in FULL["base"].items()))
    other_macs = sum(units[k].macs * n for k, n in full_network_units(other)["base"].items())
    assert (charged > 11.64) == (other_macs > reference_macs)


# --- the charge --------------------------------------------------------------------------------


def test_charge_counts_only_executed_units_per_component() -> None:
    orin = _quiet("orin")
    rng = np.random.default_rng(0)
    units = {
        "selection": {"selection_network": 1},
        "adapter": {"device_adapter": 1},
        "base": {**FIXED, **_modules({1: 2, 2: 1, 3: 1, 4: 1})},
    }
    charged = orin.charge(_trace(units), rng)
    cost = {u: orin.unit_cost_ms(u, CATALOG) for u in CATALOG}
    assert charged.encoder_ms == 0.0
    assert charged.selection_ms == pytest.approx(2.45)
    assert charged.adapter_ms == pytest.approx(0.50)
    expected_base = (
        sum(cost[u] for u in FIXED) + 2 * cost["module.l1"] + cost["module.l2"] + cost["module.l3"] + cost["module.l4"]
    )
    assert charged.base_ms == pytest.approx(expected_base)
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
    assert noisy.base_ms == pytest.approx(11.64 * factor)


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
        get_profile("xavier").unit_cost_ms("warp_drive", CATALOG)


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
