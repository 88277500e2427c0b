"""Write benchmark tables into the docs from the benchmarks' JSON, so the numbers in the docs cannot drift.

A table lives between two markers in a markdown file::

    <!-- table:NAME -->
    ...replaced on every update...
    <!-- /table:NAME -->

``python pipelines/doc_tables.py NAME results.json [--doc docs/benchmarks.md]`` renders table NAME from a
benchmark's JSON and replaces the text between its markers; the benchmark scripts call :func:`update` when
run with ``--update-docs``. Names: ``real-stereo``, ``real-multiview`` (``bench_real.py``),
``refine-threads`` (``bench_refine.py`` section 4) and ``eth3d`` (``results.json`` of ``xrefine-sfm eth3d``
or ``xrefine-sfm demo``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
DOCS = REPOSITORY / "docs"
DEFAULT_DOC = DOCS / "benchmarks.md"
# An absolute path standing alone or after = or , (``--official /x.pth``, ``v8=weights=/x.pt,...``).
ABSOLUTE_PATH = re.compile(r"(?<![^\s=,])/[^\s,]+")


def write_results(output: Path, result: dict, table: str) -> None:
    """A benchmark's ending: its table printed, its JSON at ``output`` and the table next to it (.md)."""
    print(table, end="")
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=1) + "\n")
    output.with_suffix(".md").write_text(table)


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def pct(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{100 * value:.{digits}f} %"


def repository_relative(command: str, root: Path = REPOSITORY) -> str:
    """``command`` with its absolute paths made relative to the repository: the docs name what a reader of
    any checkout can run, not the folders of the machine the benchmark ran on."""
    return ABSOLUTE_PATH.sub(lambda m: os.path.relpath(m.group(0), root), command)


def source_line(result: dict, default: str) -> str:
    """Which command made the table: the reader reruns it to check."""
    command = result.get("command", default) if isinstance(result, dict) else default
    return f"Written by `pipelines/doc_tables.py` from the JSON of `{repository_relative(command)}`."


def real_stereo(result: dict) -> str:
    """bench_real.py, motorcycle stereo: every start and method over all keypoints."""
    rows = [
        [
            r["start"],
            r["method"],
            str(r["n"]),
            num(r["median"]),
            num(r["p90"]),
            num(r["p99"]),
            pct(r["worse"]),
            pct(r["better"]),
        ]
        for r in result["stereo"]["rows"]
        if r["subset"] == "all"
    ]
    headers = ["start", "method", "n", "median px", "p90", "p99", "> 0.5 px worse", "> 0.5 px better"]
    return markdown_table(headers, rows) + "\n\n" + source_line(result, "pipelines/bench_real.py")


def real_multiview(result: dict) -> str:
    """bench_real.py, Sacre Coeur: held-out reprojection and the known-pose triangulation."""
    rows = []
    for r in result["multiview"]["rows"]:
        h, k = r["held_out"], r["known_pose"]
        rows.append(
            [
                r["set"],
                r["method"],
                num(h["median"]),
                num(h["mean"]),
                num(h["p90"]),
                str(k["points"]),
                num(k["reprojection_error"]),
            ]
        )
    headers = [
        "keypoints",
        "method",
        "held-out median px",
        "mean",
        "p90",
        "known-pose points",
        "reprojection error px",
    ]
    return markdown_table(headers, rows) + "\n\n" + source_line(result, "pipelines/bench_real.py")


def refine_threads(result: dict) -> str:
    """bench_refine.py section 4: wall time per thread setting, idle and with busy processes."""
    rows = [
        [
            str(r["busy_processes"]),
            r["setting"],
            num(r["total_s"], 1),
            num(r["ratio_to_one_thread"], 2),
        ]
        for r in result["threads_sweep"]
    ]
    cores = result.get("cpu_count")
    note = f"{cores} cores; load average at the start {num(result['load_average_start'][0], 1)}."
    table = markdown_table(["busy processes", "setting", "total s", "x --threads 1"], rows)
    return table + "\n\n" + note + " " + source_line(result, "pipelines/bench_refine.py --sections 4")


def eth3d(result: list[dict]) -> str:
    """results.json of the ETH3D runner (and the demo): accuracy and completeness per run, in %."""
    rows = []
    for r in result:
        ev = r["evaluation"]
        tolerances = "/".join(f"{100 * t:g}" for t in ev["tolerances"])
        rows.append(
            [
                r["scene"],
                r["features"],
                r["method"] if r["method"] == "none" else f"{r['method']} ({r['weights']})",
                " / ".join(f"{100 * a:.2f}" for a in ev["accuracies"]),
                " / ".join(f"{100 * c:.2f}" for c in ev["completenesses"]),
                str(r["triangulation"]["num_points3D"]),
            ]
        )
    headers = ["scene", "keypoints", "refinement", "accuracy %", "completeness %", "points"]
    unit = f"Tolerances {tolerances} cm." if rows else ""
    return markdown_table(headers, rows) + "\n\n" + unit


RENDERERS: dict[str, Callable] = {
    "real-stereo": real_stereo,
    "real-multiview": real_multiview,
    "refine-threads": refine_threads,
    "eth3d": eth3d,
}


def replace_table(text: str, name: str, table: str) -> str:
    """Replace what stands between the markers of table NAME; a missing marker pair is an error."""
    pattern = re.compile(
        rf"(<!-- table:{re.escape(name)} -->\n).*?(<!-- /table:{re.escape(name)} -->)", re.DOTALL
    )
    if not pattern.search(text):
        raise ValueError(f"no <!-- table:{name} --> ... <!-- /table:{name} --> markers")
    return pattern.sub(lambda m: m.group(1) + table.rstrip() + "\n" + m.group(2), text, count=1)


def update(name: str, result: dict | list, doc: Path = DEFAULT_DOC, marker: str | None = None) -> None:
    """Render table NAME from a benchmark result and write it between the markers MARKER (default NAME)."""
    if name not in RENDERERS:
        raise ValueError(f"unknown table {name!r}: choose from {', '.join(RENDERERS)}")
    text = doc.read_text()
    new = replace_table(text, marker or name, RENDERERS[name](result))
    if new != text:
        tmp = doc.with_name(doc.name + ".tmp")
        tmp.write_text(new)
        tmp.replace(doc)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("name", choices=sorted(RENDERERS), help="which table to render")
    parser.add_argument("json", type=Path, help="the benchmark's JSON output")
    parser.add_argument("--doc", type=Path, default=DEFAULT_DOC, help="markdown file holding the markers")
    parser.add_argument("--marker", help="marker name in the file, when it differs from the table name")
    args = parser.parse_args(argv)
    try:
        result = json.loads(args.json.read_text())
    except (OSError, ValueError) as exc:
        return fail(args.json, exc)
    try:
        update(args.name, result, args.doc, args.marker)
    except KeyError as exc:
        return fail(args.json, f"no {exc} entry: not the JSON of a {args.name} benchmark")
    except (OSError, ValueError) as exc:
        return fail(args.doc, exc)
    return 0


def fail(path: Path, problem: object) -> int:
    """The one-line error of the CLI, naming the file at fault."""
    print(f"doc_tables.py: error: {path}: {problem}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
