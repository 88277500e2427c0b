"""pipelines/bench_rotation.py: one turned scene, its table and JSON."""

from __future__ import annotations

import json


def test_the_benchmark_scores_the_turned_members(load_pipeline, tmp_path, default_weights):
    bench = load_pipeline("bench_rotation")
    result = bench.main(
        ["--turns", "40", "--thresholds", "0", "20", "--threads", "1", "--output", str(tmp_path)]
    )
    scene = result["scenes"][0]
    rows = scene["rows"]
    assert scene["members"] > scene["turned"] > scene["agreeing"] > 300
    # measured: agreeing members 0.805 px median off, 0.158 turned; the others unchanged
    assert rows["agreeing"]["20"][0] < rows["agreeing"]["0"][0] - 0.3
    assert rows["others"]["20"] == rows["others"]["0"]
    assert json.loads((tmp_path / "bench_rotation.json").read_text())["thresholds"] == [0.0, 20.0]
    assert "| 40 deg | agreeing (" in (tmp_path / "bench_rotation.md").read_text()
