"""Tests for modec.emulation.budget: the Table A.13 presets, the clipped normal and the constraint stream."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modec.emulation.budget import (
    DEFAULT_PRESET_BY_DEVICE,
    MIN_CONSTRAINT_MS,
    PRESETS,
    ConstraintDistribution,
    ConstraintStream,
    get_preset,
    parse_spec,
)
from modec.errors import ConfigError

N_SAMPLES = 20_000

TABLE_A13 = {
    "orin-10-2": (10, 2),
    "orin-12-1": (12, 1),
    "orin-12-2": (12, 2),
    "orin-12-4": (12, 4),
    "orin-14-2": (14, 2),
    "xavier-15-4": (15, 4),
    "xavier-18-1.5": (18, 1.5),
    "xavier-18-4": (18, 4),
    "xavier-18-6": (18, 6),
    "xavier-21-4": (21, 4),
}


def _phi(z: float) -> float:
    return math.exp(-z * z / 2) / math.sqrt(2 * math.pi)


def _cdf(z: float) -> float:
    return 0.5 * (1 + math.erf(z / math.sqrt(2)))


# A normal *clipped* (censored) at +/- 2 sigma keeps the tail mass at the bounds:
# Var = int_{-2}^{2} z^2 phi + 2 * 4 * (1 - Phi(2)) = (2 Phi(2) - 1) - 4 phi(2) + 8 (1 - Phi(2)).
# That is 0.9594^2. (0.8796 would be the *truncated* normal, which resamples the tails instead.)
CLIPPED_STD_RATIO = math.sqrt((2 * _cdf(2) - 1) - 4 * _phi(2) + 8 * (1 - _cdf(2)))
TAIL_MASS = 1 - _cdf(2)  # probability of landing exactly on each bound


def test_clipped_std_ratio_value() -> None:
    assert pytest.approx(0.9594, abs=1e-4) == CLIPPED_STD_RATIO


def test_every_table_a13_row_is_a_preset() -> None:
    for name, (mean, std) in TABLE_A13.items():
        preset = get_preset(name)
        assert (preset.mean, preset.std, preset.relative) == (mean, std, False), name
        assert preset.bounds() == (mean - 2 * std, mean + 2 * std)


def test_nano_and_host_presets_exist() -> None:
    nano = [n for n in PRESETS if n.startswith("nano-")]
    host = [n for n in PRESETS if n.startswith("host-")]
    assert len(nano) == 5 and host
    # Nano is 2x Xavier (devices: Nano 3x Orin, Xavier 1.5x Orin)
    for name, (mean, std) in TABLE_A13.items():
        if name.startswith("xavier-"):
            nano_preset = get_preset(f"nano-{2 * mean:g}-{2 * std:g}")
            assert (nano_preset.mean, nano_preset.std) == (2 * mean, 2 * std)
    assert all(get_preset(n).relative for n in host)
    assert not any(get_preset(n).relative for n in PRESETS if not n.startswith("host-"))


def test_default_presets_exist_for_every_device() -> None:
    assert set(DEFAULT_PRESET_BY_DEVICE) == {"orin", "xavier", "nano", "host"}
    for name in DEFAULT_PRESET_BY_DEVICE.values():
        get_preset(name)


def test_unknown_preset_is_a_config_error_naming_it() -> None:
    with pytest.raises(ConfigError, match="orin-99-1") as info:
        get_preset("orin-99-1")
    assert "orin-12-2" in str(info.value)  # lists the known ones


@pytest.mark.parametrize("name", [*TABLE_A13, "nano-36-12", "nano-30-8"])
def test_sample_statistics(name: str) -> None:
    preset = get_preset(name)
    low, high = preset.bounds()
    values = preset.sample(np.random.default_rng(0), N_SAMPLES, full_latency_ms=123.0).astype(np.float64)
    assert values.dtype == np.float64 and values.shape == (N_SAMPLES,)
    assert values.min() >= np.float32(low) and values.max() <= np.float32(high)
    # clipping at mean +/- 2 std is symmetric, so the mean is kept
    assert values.mean() == pytest.approx(preset.mean, abs=5 * preset.std / math.sqrt(N_SAMPLES))
    assert values.std() < preset.std
    assert values.std() == pytest.approx(CLIPPED_STD_RATIO * preset.std, rel=0.025)
    # clipping, not truncation: about 2.3% of the samples sit exactly on each bound
    for bound in (low, high):
        share = np.mean(values == np.float32(bound))
        assert share == pytest.approx(TAIL_MASS, abs=0.006)


def test_samples_are_float32() -> None:
    assert get_preset("orin-12-2").sample(np.random.default_rng(0), 5, 1.0).dtype == np.float32


def test_zero_std_gives_the_mean() -> None:
    values = ConstraintDistribution(mean=7.5, std=0).sample(np.random.default_rng(0), 100, 1.0)
    assert (values == np.float32(7.5)).all()


def test_explicit_bounds_are_used() -> None:
    dist = ConstraintDistribution(mean=12, std=4, low=11, high=12.5)
    values = dist.sample(np.random.default_rng(0), 5000, 1.0)
    assert values.min() == np.float32(11) and values.max() == np.float32(12.5)


def test_constraints_never_go_below_the_floor() -> None:
    dist = ConstraintDistribution(mean=0.2, std=1.0)  # default low is -1.8
    values = dist.sample(np.random.default_rng(0), 5000, 1.0)
    assert values.min() == np.float32(MIN_CONSTRAINT_MS)


@pytest.mark.parametrize("full_latency_ms", [1.0, 12.0, 36.0])
def test_relative_presets_scale_with_full_latency(full_latency_ms: float) -> None:
    preset = get_preset("host-1.2-0.2")
    values = preset.sample(np.random.default_rng(0), N_SAMPLES, full_latency_ms).astype(np.float64)
    low, high = preset.bounds()
    assert values.min() >= np.float32(low * full_latency_ms)
    assert values.max() <= np.float32(high * full_latency_ms) * (1 + 1e-6)
    assert values.mean() == pytest.approx(1.2 * full_latency_ms, rel=0.01)
    assert values.std() == pytest.approx(CLIPPED_STD_RATIO * 0.2 * full_latency_ms, rel=0.025)


def test_relative_scaling_is_exact_and_absolute_presets_ignore_full_latency() -> None:
    host = get_preset("host-1-0.1")
    at_10 = host.sample(np.random.default_rng(3), 1000, 10.0)
    at_20 = host.sample(np.random.default_rng(3), 1000, 20.0)
    assert (at_20 == 2 * at_10).all()
    orin = get_preset("orin-12-2")
    assert (
        orin.sample(np.random.default_rng(3), 1000, 10.0) == orin.sample(np.random.default_rng(3), 1000, 99.0)
    ).all()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mean": 12, "std": 2, "low": 14, "high": 10},
        {"mean": 12, "std": 2, "low": 17},  # above the default high of 16
        {"mean": 12, "std": 2, "high": 7},  # below the default low of 8
        {"mean": 0, "std": 1},
        {"mean": -5, "std": 1},
        {"mean": 12, "std": -1},
        {"mean": 12, "std": 1, "unknown": 3},
    ],
)
def test_invalid_distribution_is_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        ConstraintDistribution(**kwargs)


# --- ConstraintStream --------------------------------------------------------------------------


def _stream(actor_id: str = "orin-0", seed: int = 7, preset: str = "orin-12-2") -> ConstraintStream:
    return ConstraintStream(get_preset(preset), seed, actor_id)


def test_stream_is_reproducible_across_instances() -> None:
    a = _stream().take(0, 1000, 12.0)
    b = _stream().take(0, 1000, 12.0)
    assert a.dtype == np.float32 and a.shape == (1000,)
    assert (a == b).all()


def test_a_re_asked_range_returns_identical_values() -> None:
    stream = _stream()
    first = stream.take(300, 100, 12.0)
    stream.take(0, 5000, 12.0)  # asking other ranges in between changes nothing
    assert (stream.take(300, 100, 12.0) == first).all()


@pytest.mark.parametrize(
    ("start", "count"),
    [(0, 1), (255, 1), (255, 2), (250, 20), (256, 256), (100, 600), (511, 258), (1000, 1)],
)
def test_ranges_equal_the_slice_of_a_long_take(start: int, count: int) -> None:
    long = _stream().take(0, 2048, 12.0)
    part = _stream().take(start, count, 12.0)
    assert part.shape == (count,)
    assert (part == long[start : start + count]).all()


def test_streams_differ_between_actors_and_seeds() -> None:
    base = _stream("orin-0", 7).take(0, 512, 12.0)
    assert not np.array_equal(base, _stream("orin-1", 7).take(0, 512, 12.0))
    assert not np.array_equal(base, _stream("orin-0", 8).take(0, 512, 12.0))
    # consecutive blocks of one actor differ too
    assert not np.array_equal(base[:256], base[256:])


def test_streams_of_short_actor_ids_that_extend_each_other_do_not_repeat() -> None:
    # The entropy of block b of actor "1" is [seed, ord("1"), b]; block 48 (= ord("0")) is
    # [seed, *b"10"], and numpy's SeedSequence pads entropy of up to 4 words with zeros, so it is the
    # same entropy as block 0 of actor "10" ([seed, *b"10", 0]): actor "10" would replay actor "1"'s
    # deadlines from step 12288 on. (Ids of 3+ characters are mixed past the pool and do not clash.)
    block = ConstraintStream.BLOCK
    for short, longer in [("1", "10"), ("a", "ab")]:
        earlier = _stream(short).take(ord(longer[-1]) * block, block, 12.0)
        assert not np.array_equal(earlier, _stream(longer).take(0, block, 12.0)), (short, longer)


def test_stream_statistics_follow_the_preset() -> None:
    values = _stream(preset="xavier-18-4").take(0, N_SAMPLES, 12.0).astype(np.float64)
    assert values.min() >= 10 and values.max() <= 26
    assert values.mean() == pytest.approx(18, abs=5 * 4 / math.sqrt(N_SAMPLES))


def test_relative_stream_scales_with_full_latency() -> None:
    stream = _stream(preset="host-0.8-0.1")
    assert (stream.take(0, 300, 20.0) == 2 * stream.take(0, 300, 10.0)).all()


# --- budget specs: any constraint, not only the presets -------------------------------------------


def stream_of(spec: str, full_latency_ms: float = 1.0, n: int = N_SAMPLES) -> np.ndarray:
    return ConstraintStream(parse_spec(spec), seed=0, actor_id="orin-0").take(0, n, full_latency_ms)


def test_a_preset_name_is_a_spec() -> None:
    assert parse_spec("orin-10-2") is get_preset("orin-10-2")


def test_normal_spec_clips_to_two_std_unless_told_and_can_be_set() -> None:
    values = stream_of("normal:9:3")
    assert values.min() == pytest.approx(3.0) and values.max() == pytest.approx(15.0)
    assert values.mean() == pytest.approx(9.0, abs=0.1)
    values = stream_of("normal:9:3:6:10")
    assert values.min() == pytest.approx(6.0) and values.max() == pytest.approx(10.0)


def test_fixed_and_uniform_specs() -> None:
    assert set(stream_of("fixed:8", n=300).tolist()) == {8.0}
    values = stream_of("uniform:8:16")
    assert 8 <= values.min() < 8.05 and 15.95 < values.max() <= 16 and values.mean() == pytest.approx(12, abs=0.1)


def test_relative_specs_scale_with_the_devices_full_latency() -> None:
    assert set(stream_of("fixed:0.8x", full_latency_ms=12.5, n=10).tolist()) == {10.0}
    values = stream_of("normal:0.9x:0.1x", full_latency_ms=20.0)
    assert values.mean() == pytest.approx(18.0, abs=0.1) and values.max() == pytest.approx(22.0)
    assert stream_of("uniform:0.5X:1x", full_latency_ms=10.0).max() <= 10.0


def test_a_trace_is_replayed_in_order_and_loops(tmp_path) -> None:
    path = tmp_path / "trace.txt"
    path.write_text("# ms\n8\n\n10  # Table A.12\n12.5\n")
    stream = ConstraintStream(parse_spec(f"trace:{path}"), seed=0, actor_id="a")
    assert stream.take(0, 7, 1.0).tolist() == [8, 10, 12.5, 8, 10, 12.5, 8]
    # any range, across the stream's internal blocks, is the trace at those positions
    assert stream.take(254, 4, 1.0).tolist() == [[8, 10, 12.5][i % 3] for i in range(254, 258)]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("normal:9", "normal takes MEAN:STD[:LOW:HIGH]"),
        ("normal:9:3:1", "normal takes MEAN:STD[:LOW:HIGH]"),
        ("normal:9:-3", "greater than or equal to 0"),
        ("normal:9:3:12:6", "above high"),
        ("normal:9x:3", "mixes ms and fractions"),
        ("fixed:abc", "not one"),
        ("fixed:0", "must be > 0"),
        ("fixed:inf", "finite"),
        ("uniform:16:8", "0 < LOW <= HIGH"),
        ("gamma:2:3", "unknown budget spec"),
        ("orin-99-1", "unknown budget spec"),
        ("trace:/no/such/file.txt", "cannot read the trace"),
    ],
)
def test_a_bad_spec_names_the_problem_and_the_accepted_forms(spec: str, message: str) -> None:
    with pytest.raises(ConfigError, match="budget spec") as info:
        parse_spec(spec)
    assert message in str(info.value)
    if "unknown" in message or "takes" in message:
        assert "fixed:MS" in str(info.value) and "trace:PATH" in str(info.value) and "orin-10-2" in str(info.value)


@pytest.mark.parametrize(("content", "line"), [("8\nfast\n", 2), ("8\n-1\n", 2), ("nan\n", 1)])
def test_a_bad_trace_line_is_named(tmp_path, content: str, line: int) -> None:
    path = tmp_path / "trace.txt"
    path.write_text(content)
    with pytest.raises(ConfigError, match=f"line {line} of"):
        parse_spec(f"trace:{path}")
    path.write_text("# nothing\n")
    with pytest.raises(ConfigError, match="holds no constraint"):
        parse_spec(f"trace:{path}")
