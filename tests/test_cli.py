"""The `xrefine-sfm` entry point: only the chosen subcommand is imported, help texts say what they should,
and every subcommand fails the same way (one `xrefine-sfm SUBCOMMAND: error:` line, exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from xrefine_sfm.cli import SUBCOMMANDS, HelpFormatter, build_parser, chosen_command, main

HEAVY = ("torch", "open3d", "pycolmap", "h5py", "scipy", "matplotlib")


def imported_after(argv: list[str]) -> tuple[int, list[str], str]:
    """Run ``main(argv)`` in a fresh interpreter; its exit code, the heavy modules it loaded, its stdout."""
    code = (
        "import json, sys\nfrom xrefine_sfm.cli import main\ntry:\n    rc = main(json.loads(sys.argv[1]))\n"
        "except SystemExit as e:\n    rc = e.code\n"
        "print(json.dumps([rc, sorted(m for m in json.loads(sys.argv[2]) if m in sys.modules)]))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, json.dumps(argv), json.dumps(HEAVY)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    rc, modules = json.loads(result.stdout.strip().splitlines()[-1])
    return rc, modules, result.stdout


@pytest.mark.parametrize("argv", [["--help"], ["--version"], []])
def test_top_level_help_and_version_import_no_heavy_module(argv):
    rc, modules, stdout = imported_after(argv)
    assert rc == 0
    assert modules == []
    if argv == ["--version"]:
        assert "xrefine-sfm 0.1.0" in stdout
    else:
        assert all(name in stdout for name in SUBCOMMANDS)


@pytest.mark.parametrize("command", ["refine", "refine-hloc"])
def test_refine_help_loads_no_torch(command):
    """The flags come from RefineOptions, which lives apart from the engine: torch loads when a run starts."""
    rc, modules, stdout = imported_after([command, "--help"])
    assert rc == 0 and "--reference-mode" in stdout
    assert "torch" not in modules


def test_subcommand_help_imports_only_its_own_module():
    rc, modules, stdout = imported_after(["eval-eth3d", "--help"])
    assert rc == 0
    assert "torch" not in modules and "pycolmap" not in modules  # the evaluator needs neither
    assert "--reconstruction_ply_path" in stdout


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_every_subcommand_module_is_thin_and_describes_itself(command):
    """Each command module lives in xrefine_sfm.cli and its --help description
    is its library's docstring, as before the split."""
    module_name = SUBCOMMANDS[command][0]
    assert module_name.startswith("xrefine_sfm.cli.")
    parser = build_parser(command)
    subparser = parser._subparsers._group_actions[0].choices[command]
    module = subparser.get_default("_module")
    assert module.__name__ == module_name and callable(module.add_arguments) and callable(module.run)
    assert subparser.description == (getattr(module, "DESCRIPTION", None) or module.__doc__).strip()


def test_chosen_command_is_the_first_word():
    assert chosen_command(["refine", "--database", "x"]) == "refine"
    assert chosen_command(["--version"]) is None
    assert chosen_command(["nonsense", "refine"]) is None


@pytest.mark.parametrize("command", ["refine", "triangulate", "eth3d", "train"])
def test_help_prints_defaults_only_where_they_inform(command, capsys):
    parser = build_parser(command)
    with pytest.raises(SystemExit):
        parser.parse_args([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())  # unwrapped
    assert "(default: None)" not in text
    assert "(default: False)" not in text
    subparser = parser._subparsers._group_actions[0].choices[command]
    formatter = HelpFormatter(command)
    for action in subparser._actions:
        if action.required:
            assert "default" not in formatter._get_help_string(action), action.option_strings


def test_hand_written_defaults_are_not_doubled(capsys):
    with pytest.raises(SystemExit):
        main(["refine", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert text.count("xrefine_small_second") == 1  # --weights says its default in its own words
    assert "(default: 1600)" in text  # --max-edge: an informative default is still shown


def test_every_subcommand_error_has_one_prefixed_line_and_exit_2(tmp_path, capsys):
    missing = tmp_path / "missing.ply"
    assert (
        main(
            [
                "eval-eth3d",
                "--reconstruction-ply-path",
                str(missing),
                "--ground-truth-mlp-path",
                str(tmp_path / "scan.mlp"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("xrefine-sfm eval-eth3d: error: ") and str(missing) in err[0]
    assert main(["refine", "--database", str(tmp_path / "none.db"), "--image-path", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"xrefine-sfm refine: error: {tmp_path / 'none.db'}: database not found"]


def test_package_import_sets_a_passive_openmp_wait_unless_the_user_chose():
    def policy(env: dict) -> str:
        code = "import xrefine_sfm, os; print(os.environ['OMP_WAIT_POLICY'])"
        environ = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        return subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, env={**environ, **env}
        ).stdout.strip()

    assert policy({}) == "PASSIVE"
    assert policy({"OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE"
