"""refine-hloc: only tracked keypoints move, everything else in the file is kept, and the result equals
refining the imported database directly."""

from __future__ import annotations

import hashlib
import shutil

import h5py
import numpy as np
import pycolmap
import pytest

from hloc_files import write_hloc_files
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.refine import refine_database
from xrefine_sfm.refine_hloc import build_database, refine_hloc_features


@pytest.fixture(scope="module")
def files(synthetic_scene_small, tmp_path_factory):
    return write_hloc_files(synthetic_scene_small, tmp_path_factory.mktemp("hloc"))


@pytest.fixture(scope="module")
def refined(files, small_aos, tmp_path_factory):
    digests = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (files.features, files.matches, files.pairs)}
    output = tmp_path_factory.mktemp("out") / "refined_features.h5"
    report = refine_hloc_features(files.features, files.matches, files.pairs, files.image_dir, output,
                                  model=small_aos, quiet=True)
    return output, report, digests


def h5_items(path):
    """name -> (dtype, shape, bytes, attrs) of every dataset; group name -> attrs of every group."""
    items = {}
    with h5py.File(path) as f:
        def visit(name, obj):
            attrs = {k: np.asarray(v).tobytes() for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                items[name] = (obj.dtype, obj.shape, obj[()].tobytes(), attrs)
            else:
                items[name] = attrs
        f.visititems(visit)
    return items


def matched_keypoints(files):
    """name -> bool [N]: keypoints with a match in any pair, from matches0 of both orders."""
    with h5py.File(files.features) as f:
        used = {n: np.zeros(len(f[n]["keypoints"]), bool) for n in files.names}
    with h5py.File(files.matches) as m:
        for a in files.names:
            for b in files.names:
                key = a.replace("/", "-") + "/" + b.replace("/", "-")
                if key in m:
                    matches0 = m[key]["matches0"][()]
                    used[a][matches0 >= 0] = True
                    used[b][matches0[matches0 >= 0]] = True
    return used


def test_inputs_unchanged(refined):
    _, _, digests = refined
    for path, digest in digests.items():
        assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, path


def test_only_tracked_keypoints_move(files, refined):
    output, report, _ = refined
    before, after = h5_items(files.features), h5_items(output)
    assert before.keys() == after.keys()
    used = matched_keypoints(files)
    moved = 0
    for name, item in before.items():
        if not name.endswith("/keypoints"):
            assert after[name] == item, name  # every other dataset and every attribute, byte for byte
            continue
        dtype, shape, data, attrs = item
        assert after[name][:2] == (dtype, shape) and after[name][3] == attrs
        old = np.frombuffer(data, dtype).reshape(shape)
        new = np.frombuffer(after[name][2], dtype).reshape(shape)
        changed = (old != new).any(axis=1)
        image = name[: -len("/keypoints")]
        assert not changed[~used[image]].any(), image
        assert np.hypot(*(new - old).T).max() < 4.0
        moved += int(changed.sum())
    assert moved == report.keypoints_refined > 100


def test_same_as_refining_the_database(files, refined, small_aos, tmp_path):
    output, _, _ = refined
    database = tmp_path / "hloc.db"
    id_by_name = build_database(files.features, files.matches, files.pairs, files.image_dir, database)
    refine_database(database, files.image_dir, tmp_path / "refined.db", model=small_aos, matches="raw", quiet=True)
    shutil.copyfile(tmp_path / "refined.db", tmp_path / "copy.db")
    with pycolmap.Database.open(tmp_path / "copy.db") as db:
        direct = {name: db.read_keypoints(i) for name, i in id_by_name.items()}
    with h5py.File(output) as f:
        for name in files.names:
            np.testing.assert_array_equal(f[name]["keypoints"][()] + np.float32(0.5), direct[name])


def test_cli(files, official_weights, tmp_path, capsys):
    output = tmp_path / "cli.h5"
    code = cli_main(["refine-hloc", "--features", str(files.features), "--matches", str(files.matches),
                     "--pairs", str(files.pairs), "--image-path", str(files.image_dir), "--output", str(output),
                     "--weights", str(official_weights["small_aos"]), "--quiet", "--max-edge", "0"])
    assert code == 0 and output.is_file()
    assert "refined" in capsys.readouterr().out


def test_cli_error_names_the_file(files, tmp_path, capsys):
    code = cli_main(["refine-hloc", "--features", str(tmp_path / "missing.h5"), "--matches", str(files.matches),
                     "--pairs", str(files.pairs), "--image-path", str(files.image_dir),
                     "--output", str(tmp_path / "o.h5")])
    assert code == 2
    assert "missing.h5: features file not found" in capsys.readouterr().err
    assert not (tmp_path / "o.h5").exists()
