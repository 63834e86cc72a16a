"""The study's statistics on known inputs: IQM, retained success, probability of improvement, the
report's tables and verdicts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rliable import metrics

from modec.evaluation.study import UNCONSTRAINED, RunRows, analyse, markdown, plots
from modec.stats import (
    improvement_probability,
    iqm_over_runs,
    mean_over_runs,
    pairwise_improvement,
    ratio_over_runs,
)

TASKS = ("reach-v3", "button-press-v3")
REPS = 300  # bootstrap resamples: enough for the verdicts here, and quick


def test_the_iqm_drops_the_outer_quarters() -> None:
    scores = np.array([[0.0], [0.5], [0.6], [1.0]])  # IQM of 0, .5, .6, 1: the middle two
    assert iqm_over_runs(scores).value == pytest.approx(0.55)
    assert mean_over_runs(scores).value == pytest.approx(0.525)
    e = iqm_over_runs(np.array([[0.2, 0.4], [0.6, 0.8], [0.3, 0.5]]))
    assert e.lo <= e.value <= e.hi and e.n == 3


def test_a_ratio_over_runs_keeps_each_runs_pair_together() -> None:
    top = np.array([[0.4], [0.8], [0.2]])
    e = ratio_over_runs(top, 2 * top)  # every run retains exactly half: so does every resample
    assert (e.value, e.lo, e.hi) == pytest.approx((0.5, 0.5, 0.5))
    spread = ratio_over_runs(np.array([[0.9], [0.3], [0.6]]), np.array([[1.0], [1.0], [1.0]]))
    assert spread.value == pytest.approx(0.6) and spread.lo < 0.6 < spread.hi
    assert ratio_over_runs(np.array([[0.5]]), np.array([[0.0]])).value == 0.0  # nothing to retain
    with pytest.raises(ValueError, match="same runs"):
        ratio_over_runs(np.ones((2, 1)), np.ones((3, 1)))


def test_the_probability_of_improvement_is_mann_whitneys() -> None:
    better = np.array([[0.9, 1.0], [0.8, 0.9], [1.0, 0.95]])
    worse = better - 0.5
    assert improvement_probability(better, worse, REPS).value == 1.0
    assert improvement_probability(worse, better, REPS).value == 0.0
    tie = improvement_probability(better, better, REPS)
    assert tie.value == 0.5 and tie.lo < 0.5 < tie.hi  # no evidence either way
    # one cell, runs interleaved: of the 9 pairs x wins three (0.9 > 0.85, 0.9 > 0.7, 0.8 > 0.7)
    x, y = np.array([[0.9], [0.8], [0.6]]), np.array([[0.85], [0.7], [0.95]])
    assert improvement_probability(x, y, REPS).value == pytest.approx(3 / 9)
    rng = np.random.default_rng(0)  # the bootstrap's numpy form is rliable's metric, ties and all
    for _ in range(20):
        a, b = rng.integers(0, 4, size=(5, 3)) / 3, rng.integers(0, 4, size=(3, 3)) / 3
        assert pairwise_improvement(a, b)[0] == pytest.approx(metrics.probability_of_improvement(a, b))


def _row(device: str, constraint: str, success: dict[str, float], miss: float = 0.0) -> dict:
    return {
        "device": device,
        "constraint": constraint,
        "success_by_task": {t: {"success": v} for t, v in success.items()},
        "miss_rate": miss,
        "miss_rate_feasible": miss,
        "executed_fraction": 0.8,
        "latency_ms": {"p50": 9.0, "p95": 11.0},
        "components_ms": {"encoder": 0.0, "selection": 2.0, "adapter": 0.5, "base": 7.5},
    }


def _runs(policy: str, constrained: float, unconstrained: float, seeds: int = 4) -> list[RunRows]:
    jitter = [0.03, -0.03, 0.05, -0.05, 0.0][:seeds]  # mean 0 over four runs
    return [
        RunRows(
            policy,
            seed,
            [
                _row("orin", "fixed:10", {t: constrained + j for t in TASKS}, miss=0.02),
                _row("orin", "orin-12-2", {t: constrained + j for t in TASKS}),
                _row("orin", "fixed:1000", {t: unconstrained for t in TASKS}),
            ],
        )
        for seed, j in zip(range(seeds), jitter, strict=True)
    ]


def test_a_study_report_of_known_runs(tmp_path: Path) -> None:
    runs = _runs("modec", 0.9, 1.0) + _runs("dsnet", 0.5, 1.0) + _runs("static", 0.88, 0.9)
    report = analyse(runs, REPS)
    assert report["cells"] == ["orin@fixed:10", "orin@orin-12-2", UNCONSTRAINED]
    modec = report["policies"]["modec"]
    assert modec["cells"]["orin@fixed:10"]["mean"]["value"] == pytest.approx(0.9, abs=1e-3)
    assert modec["cells"]["orin@fixed:10"]["retained"]["value"] == pytest.approx(0.9, abs=1e-3)
    assert modec["cells"]["orin@fixed:10"]["miss_rate"] == pytest.approx(0.02)
    misses = modec["cells"]["orin@fixed:10"]["miss_feasible"]  # the same in every run: so is every resample
    assert (misses["value"], misses["lo"], misses["hi"], misses["runs"]) == pytest.approx((0.02, 0.02, 0.02, 4))
    assert modec["cells"]["orin@fixed:10"]["component_share"]["selection"] == pytest.approx(0.2)
    assert "retained" not in modec["cells"][UNCONSTRAINED]
    static = report["policies"]["static"]["constrained"]
    assert static["retained"]["value"] == pytest.approx(0.88 / 0.9, abs=1e-3)
    assert report["improvement"]["dsnet"]["constrained"]["value"] == 1.0
    verdicts = {line["key"]: line["verdict"] for line in report["claims"]}
    assert verdicts["modec>dsnet"] == "agrees"
    assert verdicts["modec>dsnet@orin-12-2"] == "agrees"
    # static's runs: 0.88 +- 0.05 against MoDeC's 0.9 +- 0.05, four runs each: the interval straddles 0.5
    against_static = report["improvement"]["static"]["constrained"]
    assert against_static["lo"] < 0.5 < against_static["hi"]
    assert verdicts["modec>static"] == "undecided"
    # selection + adapter are 25% of the decision here; Table A.12 says 29.9% at fixed:10: within 5 points
    assert verdicts["a12-share@fixed:10"] == "agrees"
    text = markdown(report, {"seeds": 4, "goals": 10})
    assert "| orin@fixed:10 | 90.0% [" in text and "**agrees**" in text and "**undecided**" in text
    written = plots(report, tmp_path)
    assert {p.name for p in written} == {
        "study_success_orin.png",
        "study_retained_orin.png",
        "study_misses_orin.png",
        "study_tasks.png",
    }
    assert all(p.stat().st_size > 10_000 for p in written)


def test_misses_decide_where_success_cannot() -> None:
    def runs(policy: str, misses: list[float]) -> list[RunRows]:
        return [
            RunRows(
                policy,
                seed,
                [
                    _row("orin", "orin-10-2", {t: 1.0 for t in TASKS}, miss=m),
                    _row("orin", "orin-12-2", {t: 1.0 for t in TASKS}, miss=m / 2),
                    _row("orin", "fixed:1000", {t: 1.0 for t in TASKS}),
                ],
            )
            for seed, m in enumerate(misses)
        ]

    # every run succeeds everywhere; MoDeC's runs miss 1 to 2% of the feasible steps, static's 8 to 13%
    report = analyse(runs("modec", [0.01, 0.02, 0.015]) + runs("static", [0.12, 0.08, 0.13]), REPS)
    verdicts = {line["key"]: line["verdict"] for line in report["claims"]}
    assert verdicts["modec>static"] == "undecided"  # success: a tie in every cell
    met = report["improvement_misses"]["static"]["constrained"]
    assert (met["value"], met["lo"], met["hi"], met["runs"]) == (1.0, 1.0, 1.0, 3)
    assert verdicts["modec-misses<static"] == "agrees"
    # interleaved: of the 9 pairs of runs MoDeC's misses fewer in 4 (0.05 < 0.06, 0.07; 0.03 < 0.06, 0.07)
    mixed = analyse(runs("modec", [0.05, 0.03, 0.10]) + runs("static", [0.06, 0.07, 0.02]), REPS)
    assert mixed["improvement_misses"]["static"]["constrained"]["value"] == pytest.approx(4 / 9, abs=1e-3)
    assert {line["key"]: line["verdict"] for line in mixed["claims"]}["modec-misses<static"] == "undecided"
    worse = analyse(runs("modec", [0.2, 0.25, 0.3]) + runs("static", [0.01, 0.02, 0.03]), REPS)
    assert {line["key"]: line["verdict"] for line in worse["claims"]}["modec-misses<static"] == "disagrees"


def test_a_worse_modec_disagrees_and_cells_must_be_shared() -> None:
    report = analyse(_runs("modec", 0.3, 1.0) + _runs("drnet", 0.8, 1.0), REPS)
    (line,) = [c for c in report["claims"] if c["key"] == "modec>drnet"]
    assert line["verdict"] == "disagrees" and line["hi"] < 0.5
    lonely = RunRows("static", 0, [_row("xavier", "xavier-18-4", {t: 1.0 for t in TASKS})])
    with pytest.raises(ValueError, match="share no cell"):
        analyse([*_runs("modec", 0.5, 1.0, seeds=1), lonely], REPS)
