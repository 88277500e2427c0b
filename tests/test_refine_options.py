"""Options declared once (xrefine_sfm.refinement.options): one dataclass field gives the flag, its help, the
check, the report's record and the library's keyword argument."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.cli.refine import add_arguments, add_refinement_arguments, options_from_args
from xrefine_sfm.network.inference import InferenceOptions
from xrefine_sfm.refinement import options
from xrefine_sfm.refinement.cluster_options import ClusterOptions
from xrefine_sfm.refinement.engine import REFERENCE_MODES, RefineOptions


@dataclasses.dataclass
class Inner:
    level: int = options.option(3, check=options.between(1, 5), help="how much")


@dataclasses.dataclass
class Toy:
    """What a command's options look like: a number, a choice, a switch, an off-switch, a section."""

    size: float = options.option(1.0, check=options.positive, help="how big")
    colour: str = options.option("red", choices={"red": "warm", "blue": "cold"}, help="which colour")
    loud: bool = options.option(False, help="shout")
    keep: bool = options.option(True, flag="--no-keep", help="throw it away")
    only_here: str | None = options.option(None, cli="extra", type=Path, help="a command's own")
    inner: Inner = options.nested(Inner)


def toy_parser(*sections) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    for section in sections:
        options.add_arguments(parser, Toy, section)
    return parser


def test_a_field_is_a_flag_with_its_help_type_and_choices():
    parser = toy_parser(True)
    help_text = " ".join(parser.format_help().split())
    assert "which colour: red: warm; blue: cold" in help_text and "--no-keep" in help_text
    assert "--only-here" not in help_text  # another section
    args = parser.parse_args(["--size", "2.5", "--colour", "blue", "--loud", "--no-keep", "--level", "4"])
    toy = options.from_args(Toy, args)
    assert toy == Toy(size=2.5, colour="blue", loud=True, keep=False, inner=Inner(4))
    assert options.from_args(Toy, parser.parse_args([])) == Toy()
    with pytest.raises(SystemExit):
        parser.parse_args(["--colour", "green"])


def test_sections_and_extra_fields():
    args = toy_parser(True, "extra").parse_args(["--only-here", "x"])
    assert options.from_args(Toy, args).only_here is None  # not read unless asked for
    assert options.from_args(Toy, args, (True, "extra")).only_here == Path("x")
    assert options.from_args(Toy, args, loud=True, level=2) == Toy(loud=True, inner=Inner(2))


def test_check_names_the_flag_in_one_line():
    options.check(Toy())
    for toy, message in [
        (Toy(size=0), "--size 0: must be positive"),
        (Toy(colour="green"), "--colour 'green': unknown; choose from red, blue"),
        (Toy(inner=Inner(9)), "--level 9: must be between 1 and 5"),
    ]:
        with pytest.raises(XRefineError) as err:
            options.check(toy)
        assert str(err.value) == message


def test_record_and_changes_flatten_nested_options():
    toy = options.with_changes(Toy(), only_here=Path("p"), level=5)
    assert options.as_record(toy) == {
        "size": 1.0,
        "colour": "red",
        "loud": False,
        "keep": True,
        "only_here": "p",
        "level": 5,
    }
    with pytest.raises(TypeError):
        options.with_changes(Toy(), nonsense=1)


def test_every_refine_option_reaches_the_cli_the_check_and_the_record():
    """A new field of RefineOptions or of the options it nests (InferenceOptions, ClusterOptions) needs no
    other edit: refine has its flag, the record has it."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    dests = {action.dest for action in parser._actions}
    record = options.as_record(RefineOptions())
    nested = {"inference": InferenceOptions, "cluster": ClusterOptions}
    fields = [f.name for f in dataclasses.fields(RefineOptions) if f.name not in nested]
    fields += [f.name for cls in nested.values() for f in dataclasses.fields(cls)]
    assert set(fields) <= dests and set(record) == set(fields)
    args = parser.parse_args(["--database", "d", "--image-path", "i"])
    assert options.from_args(RefineOptions, args, (True, "refine", "tracks", "cluster")) == RefineOptions()


def test_refine_flags_become_the_same_options_as_the_library_arguments():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    argv = "--database d --image-path i --no-backup --passes 2 --threads 1 --reference-mode snap".split()
    parsed = options.from_args(RefineOptions, parser.parse_args(argv), (True, "refine", "tracks"))
    assert parsed == options.with_changes(
        RefineOptions(), backup=False, passes=2, threads=1, reference_mode="snap"
    )


def test_refine_hloc_gets_only_the_shared_options_with_its_narrowed_references():
    parser = argparse.ArgumentParser()
    parser.add_argument("--overwrite", action="store_true")  # refine-hloc's own, not RefineOptions.overwrite
    add_refinement_arguments(parser, {"degree": "most matches"})
    args = parser.parse_args(["--overwrite"])
    assert options_from_args(args) == RefineOptions()
    with pytest.raises(SystemExit):
        parser.parse_args(["--reference", "scale"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--dry-run"])


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"max_edge": 8}, "--max-edge 8: use 0 (full resolution) or at least 16 pixels"),
        ({"min_track_length": 1}, "--min-track-length 1: a track needs at least 2 keypoints"),
        ({"min_confidence": 1.5}, "--min-confidence 1.5: must be between 0 and 1"),
        ({"passes": 6}, "--passes 6: use 1 to 5"),
        ({"max_shift": 0.0}, "--max-shift 0.0: must be positive"),
        ({"batch_size": 0}, "--batch-size 0: must be positive"),
        ({"threads": 0}, "--threads 0: must be at least 1 (leave it out for torch's choice)"),
        ({"reference_mode": "x"}, f"--reference-mode 'x': unknown; choose from {', '.join(REFERENCE_MODES)}"),
        ({"matches": "x"}, "--matches 'x': unknown; choose from verified, raw"),
        ({"reference": "frontal"}, "--reference frontal: needs a reconstruction (--tracks-from)"),
    ],
)
def test_refine_options_check(changes, message):
    with pytest.raises(XRefineError) as err:
        options.with_changes(RefineOptions(), **changes).check()
    assert str(err.value) == message


def test_library_only_values_pass_the_check():
    """The CLI offers cpu/cuda/auto, the library also takes cuda:N (checked when the device is resolved)."""
    options.with_changes(RefineOptions(), device="cuda:1", max_edge=0).check()


def test_eth3d_refine_options_are_refine_options():
    from xrefine_sfm.eth3d.runner import RunConfig

    assert RunConfig(refine_options={"passes": 2, "threads": 1}).refine_options == {"passes": 2, "threads": 1}
    with pytest.raises(XRefineError, match="unexpected keyword argument 'pases'"):
        RunConfig(refine_options={"pases": 2})
    with pytest.raises(XRefineError, match="--passes 9: use 1 to 5"):
        RunConfig(refine_options={"passes": 9})
