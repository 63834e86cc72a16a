"""``modec encoders compare``'s table on known curves: the study's intervals over seeds, and each
encoder's probability of beating raw pixels."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from modec.encoders.compare import aggregate, markdown


def _runs(tmp_path: Path, config: str, base: float, seeds: int = 3) -> list[Path]:
    folders = []
    for seed in range(seeds):
        folder = tmp_path / f"{config}-s{seed}"
        folder.mkdir()
        curve = [
            {"env_steps": k, "mean_return": base + seed + k / 100, "success_rate": 0.1 * seed, "episodes": 3}
            for k in (100, 200)
        ]
        summary = {"learner": {"eval": {"curve": curve}, "updates": 5}, "actors": [{"bytes_per_transition": 10}]}
        (folder / "summary.json").write_text(json.dumps({**summary, "wall_s": 3.0}))
        folders.append(folder)
    return folders


def test_the_comparison_reports_intervals_over_seeds_and_the_odds_of_beating_raw(tmp_path: Path) -> None:
    table = aggregate({"raw": _runs(tmp_path, "raw", 10), "vae": _runs(tmp_path, "vae", 20)}, every=100)
    vae = table["vae"]
    assert vae["final_return"][0] == pytest.approx(23.0)  # 20 + seeds 0..2 + 200 / 100, mean
    lo, hi = vae["final_return_ci"]
    assert 22.0 <= lo < 23.0 < hi <= 24.0
    assert vae["final_success_ci"] == (0.0, 0.2)
    assert vae["beats_raw"] == {"value": 1.0, "lo": 1.0, "hi": 1.0}  # every vae run above every raw one
    assert "beats_raw" not in table["raw"]
    text = markdown(table, 200, "reach-v3")
    assert "| vae | 3 | 23.0 [" in text and "| 1.00 [1.00, 1.00] |" in text
