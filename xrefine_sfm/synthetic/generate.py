"""Render a synthetic scene in the ETH3D layout: images, calibration, laser scans and ground truth.

Writes, under the output folder:
  images/dslr_images_undistorted/DSC_XXXX.JPG
  dslr_calibration_undistorted/{cameras,images,points3D}.txt
  dslr_scan_eval/scan_alignment.mlp, scan1.ply ... scanK.ply
  ground_truth/scene.json, mesh.ply, depth/DSC_XXXX.npy (what tests need beyond ETH3D)
The same arguments give byte-identical files.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import XRefineError, logger
from .cameras import PinholeCamera, Pose, sample_intrinsics
from .eth3d_format import CAMERA_ID, write_calibration, write_mesh_ply, write_mlp, write_points_ply
from .mesh import merge
from .photometric import Photometric, develop
from .raycast import MeshRaycaster
from .render import Shader, depth_map, render, texel_sizes
from .scanner import MAX_INCLINATION_DEG, MIN_VIEWS, OCCLUSION_TOLERANCE, Station, covisible, scan
from .scenes import PRESETS
from .textures import PHOTOS, build_atlas, vertex_atlas_coordinates

VERSION = 1
IMAGE_DIR = "images/dslr_images_undistorted"
CALIBRATION_DIR = "dslr_calibration_undistorted"
SCAN_DIR = "dslr_scan_eval"
GROUND_TRUTH_DIR = "ground_truth"
SCENE_FOLDERS = (IMAGE_DIR, CALIBRATION_DIR, SCAN_DIR, GROUND_TRUTH_DIR)
DEFAULT_SCAN_STEP_DEG = {"indoor": 0.15, "outdoor": 0.1}
TEXEL_BUDGET = 24e6  # texels in the atlas at most (about 72 MB)
TEXELS_PER_PIXEL = 3.0  # and at most this many per rendered pixel: finer textures could not be seen
JPEG_QUALITY = 95


def generate_scene(
    output_dir: str | Path,
    preset: str = "indoor",
    num_images: int = 12,
    width: int = 1200,
    seed: int = 0,
    quiet: bool = False,
    supersampling: int = 3,
    scan_step_deg: float | None = None,
    overwrite: bool = False,
) -> Path:
    """Render one synthetic scene into `output_dir` (ETH3D layout) and return that folder."""
    out = Path(output_dir)
    step = _check_arguments(preset, num_images, width, supersampling, scan_step_deg)
    _prepare_folder(out, overwrite)
    say = (lambda *a: None) if quiet else logger.info
    started = time.perf_counter()

    layout_rng, camera_rng, texture_rng, photo_rng, station_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5)
    )
    layout = PRESETS[preset](layout_rng, num_images)
    mesh = merge(layout.surfaces)
    raycaster = MeshRaycaster(mesh.vertices, mesh.triangles)
    camera = sample_intrinsics(camera_rng, width)
    poses = [Pose.look_at(v.center, v.target, v.roll) for v in layout.views]
    first = int(camera_rng.integers(1, 9999 - num_images))
    basenames = [f"DSC_{first + i:04d}" for i in range(num_images)]

    budget = min(TEXEL_BUDGET, TEXELS_PER_PIXEL * num_images * camera.width * camera.height)
    texels = texel_sizes(raycaster, mesh, camera, poses, budget)
    atlas = build_atlas(mesh, texels, texture_rng)
    shader = Shader.build(
        mesh, vertex_atlas_coordinates(mesh, atlas), atlas.image, layout.lights, layout.ambient
    )
    say(
        f"{preset} scene: {len(mesh.triangles)} triangles, atlas {atlas.image.shape[1]}x{atlas.image.shape[0]} "
        f"texels ({time.perf_counter() - started:.1f} s)"
    )

    photometrics = []
    for pose, base in zip(tqdm(poses, desc="render", disable=quiet), basenames):
        photometrics.append(Photometric.sample(photo_rng))
        _write_view(
            out, base, raycaster, shader, camera, pose, supersampling, layout.sky, photometrics[-1], photo_rng
        )
    say(
        f"rendered {num_images} images of {camera.width}x{camera.height} ({time.perf_counter() - started:.1f} s)"
    )

    stations = [Station.sample(station_rng, p) for p in layout.stations]
    scans = _write_scans(out / SCAN_DIR, raycaster, stations, camera, poses, step, quiet)
    say(
        f"{len(stations)} scans with {sum(s['num_points'] for s in scans)} points "
        f"({time.perf_counter() - started:.1f} s)"
    )

    names = [f"dslr_images_undistorted/{b}.JPG" for b in basenames]
    write_calibration(out / CALIBRATION_DIR, camera, poses, names)
    write_mesh_ply(out / GROUND_TRUTH_DIR / "mesh.ply", mesh.vertices, mesh.triangles)
    scene = {
        "generator": "xrefine-sfm synth",
        "version": VERSION,
        "preset": preset,
        "seed": seed,
        "num_images": num_images,
        "width": camera.width,
        "height": camera.height,
        "supersampling": supersampling,
        "camera": {
            "camera_id": CAMERA_ID,
            "model": "PINHOLE",
            "width": camera.width,
            "height": camera.height,
            "params": camera.params,
        },
        "images": [
            {
                "image_id": i,
                "name": name,
                "qvec": list(p.qvec),
                "tvec": list(p.tvec),
                "photometric": ph.todict(),
            }
            for i, (name, p, ph) in enumerate(zip(names, poses, photometrics))
        ],
        "scans": scans,
        "scan_settings": {
            "step_deg": step,
            "max_inclination_deg": MAX_INCLINATION_DEG,
            "occlusion_tolerance_m": OCCLUSION_TOLERANCE,
            "min_views": MIN_VIEWS,
        },
        "mesh": {
            "file": "mesh.ply",
            "num_vertices": len(mesh.vertices),
            "num_triangles": len(mesh.triangles),
            "num_surfaces": len(mesh.surfaces),
        },
        "depth_maps": {
            "folder": "depth",
            "format": "float32 .npy (height, width)",
            "convention": "camera z-depth in metres of the ray through each pixel centre; inf: no surface",
        },
        "texture": {
            "atlas_width": int(atlas.image.shape[1]),
            "atlas_height": int(atlas.image.shape[0]),
            "texel_size_min_m": float(texels.min()),
            "texel_size_max_m": float(texels.max()),
            "photos": PHOTOS,
        },
    }
    (out / GROUND_TRUTH_DIR / "scene.json").write_text(json.dumps(scene, indent=1) + "\n")
    say(f"wrote {out} ({time.perf_counter() - started:.1f} s)")
    return out


def _check_arguments(
    preset: str, num_images: int, width: int, supersampling: int, scan_step_deg: float | None
) -> float:
    """Refuse bad arguments before anything is written; return the scanner step in degrees."""
    if preset not in PRESETS:
        raise XRefineError(f"preset {preset!r}: unknown scene preset (choose from {', '.join(PRESETS)})")
    if not 2 <= num_images <= 1000:
        raise XRefineError(f"num_images={num_images}: a scene needs between 2 and 1000 images")
    if not 64 <= width <= 8192:
        raise XRefineError(f"width={width}: the image width must be between 64 and 8192 pixels")
    if not 1 <= supersampling <= 8:
        raise XRefineError(f"supersampling={supersampling}: use 1 to 8 rays per pixel side")
    step = DEFAULT_SCAN_STEP_DEG[preset] if scan_step_deg is None else float(scan_step_deg)
    if not 0.005 <= step <= 5.0:
        raise XRefineError(f"scan_step_deg={step}: the scanner step must be between 0.005 and 5 degrees")
    return step


def _prepare_folder(out: Path, overwrite: bool) -> None:
    existing = [out / f for f in SCENE_FOLDERS if (out / f).exists()]
    if existing and not overwrite:
        raise XRefineError(f"{out}: already holds a scene (pass overwrite=True / --overwrite to replace it)")
    for path in existing:
        shutil.rmtree(path)
    (out / IMAGE_DIR).mkdir(parents=True)
    (out / GROUND_TRUTH_DIR / "depth").mkdir(parents=True)


def _write_view(
    out: Path,
    basename: str,
    raycaster: MeshRaycaster,
    shader: Shader,
    camera: PinholeCamera,
    pose: Pose,
    supersampling: int,
    sky: bool,
    photometric: Photometric,
    rng: np.random.Generator,
) -> None:
    """Render, develop and save one image (JPEG) and its depth map."""
    image = develop(render(raycaster, shader, camera, pose, supersampling, sky), photometric, camera, rng)
    cv2.imwrite(
        str(out / IMAGE_DIR / f"{basename}.JPG"),
        cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY],
    )
    np.save(out / GROUND_TRUTH_DIR / "depth" / f"{basename}.npy", depth_map(raycaster, camera, pose))


def _write_scans(
    directory: Path,
    raycaster: MeshRaycaster,
    stations: list[Station],
    camera: PinholeCamera,
    poses: list[Pose],
    step_deg: float,
    quiet: bool,
) -> list[dict]:
    """Scan from every station, keep the points seen by >= 2 images, write scanK.ply and the .mlp."""
    directory.mkdir(parents=True)
    records, filenames = [], []
    for k, station in enumerate(tqdm(stations, desc="scan", disable=quiet), start=1):
        points = scan(raycaster, station, step_deg)
        kept = points[covisible(raycaster, points, camera, poses)]
        filename = f"scan{k}.ply"
        write_points_ply(directory / filename, station.to_scanner(kept).astype(np.float32))
        filenames.append(filename)
        records.append(
            {
                "filename": filename,
                "global_T_scan": station.matrix.tolist(),
                "num_points": len(kept),
                "num_raw_points": len(points),
            }
        )
    write_mlp(directory / "scan_alignment.mlp", filenames, [s.matrix for s in stations])
    return records
