"""pipelines/doc_tables.py: benchmark tables written into markdown between markers, from the JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "pipelines" / "doc_tables.py"

THREADS_JSON = {
    "cpu_count": 2,
    "load_average_start": [1.5, 1.0, 0.5],
    "threads_sweep": [
        {"busy_processes": 0, "setting": "passive, --threads 1", "total_s": 20.0, "ratio_to_one_thread": 1.0},
        {"busy_processes": 2, "setting": "OpenMP default", "total_s": 130.0, "ratio_to_one_thread": 1.614},
    ],
}

DOC = (
    "# Title\n\nbefore\n\n<!-- table:refine-threads -->\nold table\n<!-- /table:refine-threads -->\n\nafter\n"
)


@pytest.fixture
def doc_tables(load_pipeline):
    return load_pipeline("doc_tables")


def test_replace_table_rewrites_only_the_text_between_the_markers(doc_tables):
    new = doc_tables.replace_table(DOC, "refine-threads", "| a |\n|---|\n| 1 |\n")
    assert new == DOC.replace("old table\n", "| a |\n|---|\n| 1 |\n")
    assert doc_tables.replace_table(new, "refine-threads", "| a |\n|---|\n| 1 |") == new  # idempotent


def test_a_missing_marker_pair_is_an_error(doc_tables):
    with pytest.raises(ValueError, match="table:real-stereo"):
        doc_tables.replace_table(DOC, "real-stereo", "x")


def test_cli_writes_the_table_from_the_benchmark_json(tmp_path):
    doc, result = tmp_path / "bench.md", tmp_path / "bench_refine.json"
    doc.write_text(DOC)
    result.write_text(json.dumps(THREADS_JSON))
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "refine-threads", str(result), "--doc", str(doc)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    text = doc.read_text()
    assert "old table" not in text and text.startswith("# Title\n\nbefore\n") and text.endswith("after\n")
    assert "| 2 | OpenMP default | 130.0 | 1.61 |" in text


def test_cli_names_the_json_that_is_not_the_benchmarks_and_leaves_the_doc_alone(tmp_path):
    doc, result = tmp_path / "bench.md", tmp_path / "other.json"
    doc.write_text(DOC)
    result.write_text(json.dumps({"rows": []}))
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "refine-threads", str(result), "--doc", str(doc)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2
    assert run.stderr.strip().splitlines() == [
        f"doc_tables.py: error: {result}: no 'threads_sweep' entry: not the JSON of a refine-threads benchmark"
    ]
    assert doc.read_text() == DOC


def test_written_by_line_names_paths_relative_to_the_repository(doc_tables):
    """The docs name a command any checkout can run, not the folders of the machine the benchmark ran on."""
    root = doc_tables.REPOSITORY
    command = (
        f"{root}/pipelines/bench_real.py --output outputs/bench_real --official "
        f"{root.parent}/shared/reference/official.pth --variant v8=weights={root.parent}/train/v8.pt,"
        f"symmetric=false --variant pinned=weights={root}/xrefine_sfm/weights/w.pt --threads 2"
    )
    assert doc_tables.source_line({"command": command}, "pipelines/bench_real.py") == (
        "Written by `pipelines/doc_tables.py` from the JSON of `pipelines/bench_real.py --output "
        "outputs/bench_real --official ../shared/reference/official.pth --variant "
        "v8=weights=../train/v8.pt,symmetric=false --variant pinned=weights=xrefine_sfm/weights/w.pt "
        "--threads 2`."
    )
    assert doc_tables.source_line({}, "pipelines/bench_refine.py --sections 4").endswith(
        "`pipelines/bench_refine.py --sections 4`."
    )
