"""The two scene presets: an indoor room and an outdoor building facade, randomised by a seed.

Each preset lays out the geometry, the capture (camera centres and look-at targets, as a photographer
would walk), the laser-scanner stations, and a view-independent lighting. The layout keeps every camera
and station clear of the geometry by construction (objects stay inside regions the walk never enters).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Surface, box, box_axes, cylinder, heightfield, plane_patch, random_relief, recess

X, Y, Z = np.eye(3)
RELIEF_SPACING = 0.012  # metres between relief vertices


@dataclass
class View:
    """Where a photographer stands and what the camera is aimed at."""

    center: np.ndarray
    target: np.ndarray
    roll: float


@dataclass
class Layout:
    """Everything a preset decides: geometry, capture, scanner stations and lighting."""

    surfaces: list[Surface]
    views: list[View]
    stations: list[np.ndarray]  # laser-scanner positions (world)
    lights: list[tuple[np.ndarray, float]]  # unit direction towards the light, strength
    ambient: float
    sky: bool  # whether rays can leave the scene (outdoor)


def _relief(
    rng: np.random.Generator,
    corner,
    s_axis,
    t_axis,
    width: float,
    height: float,
    amplitude: float,
    material: str,
) -> Surface:
    nu, nv = max(8, int(width / RELIEF_SPACING)), max(8, int(height / RELIEF_SPACING))
    return heightfield(corner, s_axis, t_axis, width, height, random_relief(rng, nu, nv, amplitude), material)


def _choice(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[int(rng.integers(len(options)))]


# ----------------------------------------------------------------------------------------------------------
def indoor(rng: np.random.Generator, num_images: int) -> Layout:
    """A room with posters and a relief on the walls, cabinets along them and a cluster of objects
    (a table with a terrain block and small items, boxes and bins around it) that the camera circles."""
    lx, ly, hz = rng.uniform(6.5, 8.5), rng.uniform(5.8, 7.0), rng.uniform(2.7, 3.2)
    surfaces = [
        plane_patch((-lx / 2, -ly / 2, 0), X, Y, lx, ly, _choice(rng, ("wood", "tiles", "stone"))),
        plane_patch((-lx / 2, ly / 2, hz), X, -Y, lx, ly, _choice(rng, ("plaster", "paint"))),
    ]
    # Walls as (corner, s axis, length); the front (s x z) faces into the room.
    walls = [
        ((lx / 2, -ly / 2, 0), -X, lx),
        ((-lx / 2, ly / 2, 0), X, lx),
        ((-lx / 2, -ly / 2, 0), Y, ly),
        ((lx / 2, ly / 2, 0), -Y, ly),
    ]
    relief_wall = int(rng.integers(4))
    relief_w, relief_h = rng.uniform(1.2, 2.0), rng.uniform(0.8, 1.2)
    relief_s0 = rng.uniform(0.5, walls[relief_wall][2] - relief_w - 0.5)
    relief_t0 = rng.uniform(0.8, 1.2)
    for k, (corner, s_axis, length) in enumerate(walls):
        corner = np.asarray(corner, float)
        material = _choice(rng, ("posters", "posters", "plaster", "paint", "brick"))
        if k == relief_wall:
            hole = (relief_s0, relief_t0, relief_s0 + relief_w, relief_t0 + relief_h)
            surfaces.append(plane_patch(corner, s_axis, Z, length, hz, material, holes=(hole,)))
            surfaces.append(
                _relief(
                    rng,
                    corner + relief_s0 * s_axis + relief_t0 * Z,
                    s_axis,
                    Z,
                    relief_w,
                    relief_h,
                    rng.uniform(0.05, 0.12),
                    "stone",
                )
            )
        else:
            surfaces.append(plane_patch(corner, s_axis, Z, length, hz, material))
    # Cabinets against the walls, kept clear of the relief.
    for _ in range(int(rng.integers(2, 5))):
        k = int(rng.integers(4))
        corner, s_axis, length = walls[k]
        width, depth, height = rng.uniform(0.6, 1.4), rng.uniform(0.3, 0.45), rng.uniform(0.5, 2.0)
        s = rng.uniform(width / 2 + 0.2, length - width / 2 - 0.2)
        if (
            k == relief_wall
            and s + width / 2 > relief_s0 - 0.1
            and s - width / 2 < relief_s0 + relief_w + 0.1
        ):
            continue
        inward = np.cross(s_axis, Z)
        base = np.asarray(corner) + s * s_axis + (0.5 * depth + 0.002) * inward
        yaw = float(np.arctan2(s_axis[1], s_axis[0]))
        surfaces += box(
            base,
            (width, depth, height),
            yaw,
            (_choice(rng, ("wood", "paint", "pictures")), "wood", "paint", "pictures", "wood"),
        )
    # The central cluster.
    centre = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), 0.0])
    surfaces += _table_with_objects(rng, centre)
    angles = rng.uniform(0, 2 * np.pi) + np.arange(5) * 2 * np.pi / 5 + rng.uniform(-0.3, 0.3, 5)
    for k, a in enumerate(angles[: int(rng.integers(4, 6))]):
        r = rng.uniform(0.95, 1.1)
        pos = centre + r * np.array([np.cos(a), np.sin(a), 0.0])
        if k % 3 == 2:
            surfaces += cylinder(
                pos,
                rng.uniform(0.12, 0.2),
                rng.uniform(0.35, 0.6),
                48,
                _choice(rng, ("paint", "pictures")),
                "paint",
            )
        else:
            size = rng.uniform(0.2, 0.44, 3)
            surfaces += box(
                pos, size, rng.uniform(0, np.pi), ("pictures", "paint", "wood", "pictures", "paint")
            )
    # The walk: an arc around the cluster (15-25 degrees per image, at most 340 in all), looking at it;
    # every fourth view looks across the room.
    rx, ry = lx / 2 - 0.9, ly / 2 - 0.9
    span = min(np.deg2rad(rng.uniform(15, 25)) * (num_images - 1), np.deg2rad(340))
    start = rng.uniform(0, 2 * np.pi)
    views = []
    for i in range(num_images):
        a = start + span * (i + rng.uniform(-0.2, 0.2)) / (num_images - 1)
        f = rng.uniform(0.9, 1.0)
        cam = np.array([f * rx * np.cos(a), f * ry * np.sin(a), rng.uniform(1.25, 1.75)])
        target = centre + np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.3, 0.9)])
        if i % 4 == 3:
            across = target - cam
            target = (
                cam + 2.5 * np.array([across[0], across[1], 0.0]) + np.array([0, 0, rng.uniform(-0.5, 0.3)])
            )
        views.append(View(cam, target, rng.uniform(-0.05, 0.05)))
    stations = []
    for a in start + span * np.array([0.25, 0.75]) + np.pi / 8:
        f = rng.uniform(0.75, 0.9)
        stations.append(np.array([f * rx * np.cos(a), f * ry * np.sin(a), rng.uniform(1.3, 1.6)]))
    lights = [(_unit([0.3, 0.2, 1.0]), 0.45), (_unit([-0.5, -0.4, 0.6]), 0.25)]
    return Layout(surfaces, views, stations, lights, ambient=0.45, sky=False)


def _table_with_objects(rng: np.random.Generator, centre: np.ndarray) -> list[Surface]:
    """A table carrying a terrain block (a relief on a box) and a few small boxes and a can."""
    tx, ty, height = rng.uniform(1.1, 1.5), rng.uniform(0.7, 0.9), rng.uniform(0.7, 0.78)
    yaw = rng.uniform(0, np.pi)
    ex, ey = box_axes(yaw)
    top_material = _choice(rng, ("wood", "paint"))
    surfaces = box(
        centre + (height - 0.05) * Z, (tx, ty, 0.05), yaw, ("wood",) * 4 + (top_material, "wood"), bottom=True
    )
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        leg = centre + sx * (tx / 2 - 0.06) * ex + sy * (ty / 2 - 0.06) * ey
        surfaces += box(leg, (0.05, 0.05, height - 0.05), yaw, ("wood",))
    on_top = centre + height * Z
    # Terrain block on one half of the table.
    bx, by, bz = rng.uniform(0.4, 0.6), rng.uniform(0.3, 0.4), rng.uniform(0.06, 0.12)
    bpos = on_top - (tx / 4) * ex + rng.uniform(-0.05, 0.05) * ey
    top_corner = bpos + bz * Z - 0.5 * bx * ex - 0.5 * by * ey
    relief = _relief(rng, top_corner, ex, ey, bx, by, rng.uniform(0.04, 0.1), "stone")
    surfaces += box(bpos, (bx, by, bz), yaw, ("stone",), top=relief)
    # Small items on the other half.
    for k in range(int(rng.integers(2, 4))):
        pos = on_top + (tx / 4 + rng.uniform(-0.12, 0.12)) * ex + (k - 1) * (ty / 3.2) * ey
        size = rng.uniform(0.08, 0.22, 3)
        surfaces += box(pos, size, rng.uniform(0, np.pi), ("pictures", "paint", "pictures", "paint", "paint"))
    can = on_top + (tx / 2 - 0.12) * ex + (ty / 2 - 0.12) * ey
    surfaces += cylinder(can, rng.uniform(0.04, 0.07), rng.uniform(0.1, 0.22), 40, "pictures", "paint")
    return surfaces


# ----------------------------------------------------------------------------------------------------------
def outdoor(rng: np.random.Generator, num_images: int) -> Layout:
    """A building front with recessed windows, a door behind steps, pilasters, cornices and relief panels,
    neighbouring blocks, street furniture and a paved ground; the camera walks along the facade."""
    floors, floor_h = int(rng.integers(2, 4)), rng.uniform(2.9, 3.3)
    cols, col_w = int(rng.integers(4, 7)), rng.uniform(2.3, 2.9)
    wf, hf = cols * col_w, floors * floor_h + rng.uniform(0.4, 0.8)
    depth_b = rng.uniform(8.0, 14.0)
    corner = np.array([-wf / 2, 0.0, 0.0])  # facade plane y = 0, s = +x, t = +z, front = -y
    facade_material = _choice(rng, ("brick", "plaster", "stone", "paint"))
    ww, wh, sill = rng.uniform(1.0, 1.4), rng.uniform(1.3, 1.6), rng.uniform(0.8, 1.0)
    door_col, steps = int(rng.integers(1, cols - 1)), int(rng.integers(2, 4))
    door_w, door_h = rng.uniform(1.3, 1.8), rng.uniform(2.1, 2.3)
    surfaces: list[Surface] = []
    holes = []
    for f in range(floors):
        for c in range(cols):
            if f == 0 and c == door_col:
                s0, t0 = c * col_w + (col_w - door_w) / 2, steps * 0.16
                holes.append((s0, t0, s0 + door_w, t0 + door_h))
                surfaces += recess(
                    corner + s0 * X + t0 * Z,
                    X,
                    Z,
                    door_w,
                    door_h,
                    0.4,
                    _choice(rng, ("wood", "paint")),
                    "plaster",
                )
                continue
            s0, t0 = c * col_w + (col_w - ww) / 2, f * floor_h + sill
            holes.append((s0, t0, s0 + ww, t0 + wh))
            depth = rng.uniform(0.12, 0.25)
            surfaces += recess(corner + s0 * X + t0 * Z, X, Z, ww, wh, depth, "window", "plaster")
            back = corner + depth * Y
            mid_s = s0 + ww / 2
            surfaces += box(
                back + mid_s * X + (t0 + 0.001) * Z - 0.026 * Y, (0.05, 0.05, wh - 0.002), 0.0, ("paint",)
            )
            surfaces += box(
                back + mid_s * X + (t0 + wh * 0.62) * Z - 0.026 * Y, (ww - 0.002, 0.05, 0.05), 0.0, ("paint",)
            )
            if f >= 1 and rng.random() < 0.6:
                panel = (s0, f * floor_h + 0.2, s0 + ww, f * floor_h + sill - 0.1)
                holes.append(panel)
                surfaces.append(
                    _relief(
                        rng,
                        corner + panel[0] * X + panel[1] * Z,
                        X,
                        Z,
                        panel[2] - panel[0],
                        panel[3] - panel[1],
                        rng.uniform(0.03, 0.08),
                        "stone",
                    )
                )
    surfaces.append(plane_patch(corner, X, Z, wf, hf, facade_material, holes=tuple(holes)))
    trim = _choice(rng, ("stone", "paint", "plaster"))
    surfaces += box(np.array([0.0, -0.1, floor_h - 0.1]), (wf + 0.2, 0.2, 0.25), 0.0, (trim,))
    surfaces += box(np.array([0.0, -0.15, hf - 0.35]), (wf + 0.3, 0.3, 0.35), 0.0, (trim,))
    for c in range(1, cols):
        surfaces += box(corner + c * col_w * X - 0.06 * Y, (0.35, 0.12, hf - 0.35), 0.0, (trim,))
    # Steps in front of the door, each higher one narrower so no two faces are coplanar.
    door_x = -wf / 2 + (door_col + 0.5) * col_w
    for k in range(steps):
        width = min(door_w + 0.8, col_w - 0.4) - 0.04 * k
        run = (steps - k) * 0.32
        surfaces += box(np.array([door_x, -run / 2, 0.0]), (width, run, (k + 1) * 0.16), 0.0, ("stone",))
    # Side walls of the building and neighbouring blocks.
    surfaces.append(plane_patch((-wf / 2, depth_b, 0), -Y, Z, depth_b, hf, facade_material))
    surfaces.append(plane_patch((wf / 2, 0, 0), Y, Z, depth_b, hf, facade_material))
    for side in (-1, 1):
        bw, bd, bh = rng.uniform(8, 12), rng.uniform(8, 12), rng.uniform(6, 12)
        pos = np.array([side * (wf / 2 + rng.uniform(3, 5) + bw / 2), rng.uniform(1.5, 3) + bd / 2, 0.0])
        material = _choice(rng, ("brick", "plaster", "paint", "stone"))
        surfaces += box(pos, (bw, bd, bh), 0.0, (material,))
    surfaces += _street_furniture(rng, wf)
    surfaces += _ground(rng, wf)
    # The walk along the facade (1.0-1.6 m per image, at most 1.1 facade widths), with closer detail
    # shots every third view.
    views = []
    walk = min(rng.uniform(1.0, 1.6) * (num_images - 1), 1.1 * wf)
    x0 = rng.uniform(-0.55 * wf, 0.55 * wf - walk)
    xs = x0 + np.linspace(0.0, walk, num_images) + rng.uniform(-0.2, 0.2, num_images)
    for i, x in enumerate(xs):
        y = rng.uniform(-4.6, -3.8) if i % 3 == 1 else rng.uniform(-9.0, -5.5)
        cam = np.array([x, y, rng.uniform(1.5, 1.8)])
        aim = np.clip(
            x + rng.uniform(-0.2, 0.2) * wf, -0.4 * wf, 0.4 * wf
        )  # on the facade, obliquely at the ends
        target = np.array([aim, 0.0, rng.uniform(1.0, 0.4 * hf)])
        views.append(View(cam, target, rng.uniform(-0.03, 0.03)))
    stations = [
        np.array([x + rng.uniform(-1, 1), rng.uniform(-7.5, -4.5), rng.uniform(1.4, 1.7)])
        for x in (-wf / 3, 0.0, wf / 3)
    ]
    elevation, azimuth = np.deg2rad(rng.uniform(25, 55)), np.deg2rad(rng.uniform(-150, -30))
    sun = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    return Layout(
        surfaces, views, stations, [(sun, 0.55), (_unit([0.2, -1.0, 0.3]), 0.15)], ambient=0.45, sky=True
    )


def _street_furniture(rng: np.random.Generator, wf: float) -> list[Surface]:
    """A bench, planters, bollards and a lamp post between the facade and the walk (y in [-3.2, -1.2])."""
    surfaces = []
    xs = rng.permutation(np.linspace(-0.45 * wf, 0.45 * wf, 7))
    surfaces += box(
        np.array([xs[0], rng.uniform(-3.0, -2.0), 0.0]), (1.6, 0.45, 0.45), rng.uniform(-0.2, 0.2), ("wood",)
    )
    for x in xs[1:3]:
        surfaces += box(
            np.array([x, rng.uniform(-3.0, -1.6), 0.0]),
            (0.8, 0.8, 0.6),
            rng.uniform(0, 1.5),
            ("stone", "paint"),
        )
    for x in xs[3:6]:
        surfaces += cylinder(np.array([x, rng.uniform(-2.6, -1.4), 0.0]), 0.1, 0.9, 32, "paint", "paint")
    surfaces += cylinder(np.array([xs[6], rng.uniform(-3.2, -2.6), 0.0]), 0.07, 4.0, 32, "paint", "paint")
    return surfaces


def _ground(rng: np.random.Generator, wf: float) -> list[Surface]:
    """The ground plane z = 0: 3 m tiles in front of the building, four large strips around them."""
    near = _choice(rng, ("stone", "tiles", "ground"))
    far = _choice(rng, ("ground", "stone"))
    x1 = 3.0 * np.ceil((wf / 2 + 6.0) / 3.0)
    y1, big = 15.0, 80.0
    surfaces = [
        plane_patch((x, y, 0), X, Y, 3.0, 3.0, near)
        for x in np.arange(-x1, x1, 3.0)
        for y in np.arange(-y1, 0.0, 3.0)
    ]
    surfaces += [
        plane_patch((-big, -big, 0), X, Y, big - x1, 2 * big, far),
        plane_patch((x1, -big, 0), X, Y, big - x1, 2 * big, far),
        plane_patch((-x1, -big, 0), X, Y, 2 * x1, big - y1, far),
        plane_patch((-x1, 0, 0), X, Y, 2 * x1, big, far),
    ]
    return surfaces


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


PRESETS = {"indoor": indoor, "outdoor": outdoor}
