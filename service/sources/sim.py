"""Generated indoor RGB-D sequences with exact ground truth (pybullet, CPU tiny renderer).

A scene is a room (floor and four walls), 2 to 5 pieces of furniture (tables from ``pybullet_data``, and a
shelf and cabinets built from boxes), 0 to 2 pictures fixed to the walls, and 10 to 40 small objects
(``pybullet_data``'s mug, duck, teddy, lego, jenga, cube, ball, tray and random objects) dropped onto the
furniture, into trays, onto each other, against each other and onto the floor, then settled by the physics. The camera orbits
the scene once at a varying radius and height, looking at the near side of the scene, so that every
object is seen several times from different sides.

On-disk layout (``generate`` writes it, ``SimSource`` reads it; every file is deterministic per seed)::

    DIR/meta.json            {"format": "ssg-sim", "version": 1, "seed", "frames", "width", "height",
                              "noise", "depth_scale": 1000.0, "K": 3x3 rows, "background_classes"}
    DIR/frames.json          [{"index", "timestamp", "pose": 4x4 camera-to-world rows (OpenCV camera),
                               "rgb", "depth", "instances": paths relative to DIR}, ...]
    DIR/rgb/000000.png       colour, 8-bit RGB
    DIR/depth/000000.png     depth, 16-bit, millimetres, 0 = no measurement (noise applied)
    DIR/instances/000000.png instance id per pixel, 16-bit, 0 = nothing rendered (outside the room)
    DIR/gt/objects.json      [{"id", "class_name", "asset", "background", "bbox_min", "bbox_max",
                               "position", "orientation_xyzw", "n_points",
                               "frames_visible", "max_pixels"}, ...]  (visibility in the rendered frames)
    DIR/gt/points.npz        "obj_<id>": (N, 3) float32 surface samples in the world frame, per object;
                             "vis_<id>": (N,) bool, the sample is seen (unoccluded) in at least one frame
    DIR/gt/relations.json    [{"subject", "predicate", "object", "rule"}, ...]
    DIR/gt/poses.json        the true camera-to-world poses (``frames.json`` has the jittered ones)
    DIR/preview.png          with ``preview=True``: contact sheet of RGB, depth and instances

Instance ids: the floor and the walls are instances too (classes ``floor`` and ``wall``, flagged
``background``); evaluation excludes background classes. Ids start at 1 in creation order: floor, walls,
furniture, pictures, small objects.

Ground-truth relations, each with the rule that produced it (contacts come from ``getContactPoints`` after
the physics settled, support normals from the contact normal on the lower body):

- ``STANDING_ON``: in contact, the subject's centre above the contact, support normal within 45 deg of up;
  static furniture on the floor by construction;
- ``LYING_ON``: as standing on, for flat subjects (height < half the smaller horizontal extent);
- ``INSIDE``: supported by a container (tray) with the subject's centre inside the container's box;
- ``SUPPORTED_BY``: in contact with an inclined support normal (leaning on it);
- ``ATTACHED_TO``: pictures fixed to a wall;
- ``TOUCHING``: in contact without support (emitted once per pair, lower id as subject);
- ``CLOSE_BY``: surfaces closer than 0.2 m without contact, between non-background objects (once per pair).
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Bool, Float

from service.errors import InvalidInput
from service.records import PREDICATES, Frame
from service.sources.base import (
    Calibration,
    FrameSelection,
    check_intrinsics,
    check_pose,
    frame_errors,
    metric_depth,
    read_image,
)

FORMAT_NAME = "ssg-sim"
FORMAT_VERSION = 1
DEPTH_SCALE = 1000.0
BACKGROUND_CLASSES: tuple[str, ...] = ("floor", "wall")
SYMMETRIC_PREDICATES: frozenset[str] = frozenset({"TOUCHING", "CLOSE_BY"})
_NEAR, _FAR = 0.05, 20.0
_FPS = 10.0
_CLOSE_BY_M = 0.2


# ----------------------------------------------------------------------------------------------- ground truth


@dataclass(frozen=True, eq=False)
class GTObject:
    """One ground-truth instance; ``id`` is its value in the instance masks."""

    id: int
    class_name: str
    asset: str
    background: bool
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    points: Float[np.ndarray, "N 3"]
    """Surface samples in the world frame (float32)."""
    frames_visible: int = -1
    """Frames of the sequence in which at least one pixel shows the object (-1: not recorded)."""
    seen: Bool[np.ndarray, "N"] | None = None  # noqa: F821 (jaxtyping dimension name)
    """Per point of ``points``: seen unoccluded in at least one frame (``None``: not recorded). A bottom
    face resting on a support or the back of a picture is never seen, so no map can hold it."""

    @property
    def seen_points(self) -> Float[np.ndarray, "M 3"]:
        """The surface samples some frame shows (all of them when visibility was not recorded)."""
        return self.points if self.seen is None else self.points[self.seen]


@dataclass(frozen=True)
class GTRelation:
    """``subject_id`` -[predicate]-> ``object_id``, with the rule that produced it."""

    subject_id: int
    predicate: str
    object_id: int
    rule: str


@dataclass(frozen=True, eq=False)
class SceneGroundTruth:
    """Objects and relations of one generated scene."""

    objects: tuple[GTObject, ...]
    relations: tuple[GTRelation, ...]
    background_classes: tuple[str, ...] = BACKGROUND_CLASSES

    def by_id(self, object_id: int) -> GTObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(object_id)


def load_ground_truth(directory: str | Path) -> SceneGroundTruth:
    """Read ``gt/objects.json``, ``gt/points.npz`` and ``gt/relations.json`` of a generated sequence.

    Raises:
        InvalidInput: a file is missing or malformed.
    """
    root = Path(directory)
    gt = root / "gt" if (root / "gt").is_dir() else root
    objects_path, points_path, rel_path = gt / "objects.json", gt / "points.npz", gt / "relations.json"
    for p in (objects_path, points_path, rel_path):
        if not p.is_file():
            raise InvalidInput(f"{p}: file is missing; expected the ground truth written by `ssg sim`")
    try:
        rows = json.loads(objects_path.read_text())
        rels = json.loads(rel_path.read_text())
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"{objects_path.parent}: malformed JSON in the ground truth ({exc})") from exc
    with np.load(points_path) as npz:
        points = {k: np.asarray(npz[k], dtype=np.float32) for k in npz.files if k.startswith("obj_")}
        seen_flags = {
            k: np.asarray(npz[k], dtype=bool).reshape(-1) for k in npz.files if k.startswith("vis_")
        }
    for k, v in seen_flags.items():
        if f"obj_{k[4:]}" not in points or len(points[f"obj_{k[4:]}"]) != len(v):
            raise InvalidInput(f"{points_path}: {k} does not match the points of object {k[4:]}")
    objects = []
    for r in rows:
        key = f"obj_{r['id']}"
        if key not in points:
            raise InvalidInput(f"{points_path}: no points for object {r['id']} (key {key})")
        objects.append(
            GTObject(
                id=int(r["id"]),
                class_name=str(r["class_name"]),
                asset=str(r["asset"]),
                background=bool(r["background"]),
                bbox_min=np.asarray(r["bbox_min"], dtype=np.float64),
                bbox_max=np.asarray(r["bbox_max"], dtype=np.float64),
                points=points[key].reshape(-1, 3),
                frames_visible=int(r.get("frames_visible", -1)),
                seen=seen_flags.get(f"vis_{r['id']}"),
            )
        )
    relations = []
    for r in rels:
        if r["predicate"] not in PREDICATES:
            raise InvalidInput(
                f"{rel_path}: unknown predicate {r['predicate']!r}; expected one of {PREDICATES}"
            )
        relations.append(GTRelation(int(r["subject"]), str(r["predicate"]), int(r["object"]), str(r["rule"])))
    return SceneGroundTruth(objects=tuple(objects), relations=tuple(relations))


# ----------------------------------------------------------------------------------------------- reader


class SimSource:
    """Reader of the generated layout (see the module docstring)."""

    def __init__(
        self, root: str | Path, *, selection: FrameSelection | None = None, depth_scale: float | None = None
    ) -> None:
        self.root = Path(root)
        self.name = f"sim:{self.root}"
        meta_path, frames_path = self.root / "meta.json", self.root / "frames.json"
        for p in (meta_path, frames_path):
            if not p.is_file():
                raise InvalidInput(f"{p}: file is missing; expected a sequence written by `ssg sim`")
        meta = _read_json(meta_path)
        if meta.get("format") != FORMAT_NAME:
            raise InvalidInput(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
        self.K = check_intrinsics(np.asarray(meta["K"]), str(meta_path))
        self.depth_scale = float(
            depth_scale if depth_scale is not None else meta.get("depth_scale", DEPTH_SCALE)
        )
        self.calibration = Calibration(
            self.K,
            f"{meta_path} K",
            self.depth_scale,
            "--depth-scale" if depth_scale is not None else f"{meta_path} depth_scale",
        )
        up = np.asarray(meta.get("up", (0.0, 0.0, 1.0)), np.float64).reshape(3)
        self.up: tuple[float, float, float] = tuple(float(v) for v in up / np.linalg.norm(up))  # type: ignore[assignment]
        """The world's up axis: +z as generated, moved with the world by ``transform_world``."""
        rows = _read_json(frames_path)
        if not isinstance(rows, list) or len(rows) != int(meta.get("frames", len(rows))):
            raise InvalidInput(f"{frames_path}: expected {meta.get('frames')} frames as a list")
        self._rows = rows
        self._poses = [check_pose(np.asarray(r["pose"]), f"{frames_path} frame {r['index']}") for r in rows]
        self._selected = (selection or FrameSelection()).indices(len(rows))

    def __len__(self) -> int:
        return len(self._selected)

    def __iter__(self) -> Iterator[Frame]:
        for i in self._selected:
            r = self._rows[i]
            with frame_errors(int(r["index"])):
                rgb = read_image(self.root / r["rgb"])
                raw = read_image(self.root / r["depth"], depth=True)
                inst = read_image(self.root / r["instances"], depth=True) if r.get("instances") else None
                depth = metric_depth(raw, self.depth_scale, str(self.root / r["depth"]), rgb.shape[:2])
            yield Frame(
                frame_idx=int(r["index"]),
                timestamp=float(r["timestamp"]),
                rgb=rgb,
                depth=depth,
                K=self.K.copy(),
                T_world_cam=self._poses[i],
                instances=None if inst is None else inst.astype(np.int32),
            )


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"{path}: malformed JSON ({exc})") from exc


# ----------------------------------------------------------------------------------------------- generator


@dataclass(frozen=True)
class _Asset:
    class_name: str
    urdf: str
    scale: float = 1.0
    flat: bool = False
    container: bool = False
    stackable: bool = False


_SMALL_ASSETS: tuple[_Asset, ...] = (
    _Asset("mug", "objects/mug.urdf"),
    _Asset("rubber duck", "duck_vhacd.urdf", 1.4),
    _Asset("teddy bear", "teddy_vhacd.urdf", 1.5),
    _Asset("lego brick", "lego/lego.urdf", 2.0, stackable=True),
    _Asset("jenga block", "jenga/jenga.urdf", 1.0, flat=True, stackable=True),
    _Asset("cube", "cube_small.urdf", 1.4, stackable=True),
    _Asset("ball", "soccerball.urdf", 0.12),
    _Asset("tray", "tray/traybox.urdf", 0.55, flat=True, container=True),
)
_RANDOM_URDFS = 60  # the first 60 of pybullet_data's random objects, as "toy"


@dataclass
class _Body:
    uid: int
    class_name: str
    asset: str
    background: bool
    static: bool
    flat: bool = False
    container: bool = False
    stackable: bool = False
    kind: str = "object"  # floor | wall | furniture | picture | object
    wall_uid: int | None = None
    surfaces: tuple[tuple[float, np.ndarray], ...] = ()
    """Surfaces others can be placed on: (top z, xy of the rectangle's 4 corners (4, 2))."""


def _palette(rng: np.random.Generator) -> list[float]:
    return [*(0.2 + 0.75 * rng.random(3)).tolist(), 1.0]


def _box_body(p, half: list[list[float]], offsets: list[list[float]], pos, yaw: float, rgba) -> int:
    """A static compound of boxes (one link) at ``pos`` rotated by ``yaw``."""
    n = len(half)
    col = p.createCollisionShapeArray([p.GEOM_BOX] * n, halfExtents=half, collisionFramePositions=offsets)
    vis = p.createVisualShapeArray([p.GEOM_BOX] * n, halfExtents=half, visualFramePositions=offsets)
    uid = p.createMultiBody(0, col, vis, list(pos), p.getQuaternionFromEuler([0, 0, yaw]))
    p.changeVisualShape(uid, -1, rgbaColor=rgba)
    return uid


def _rect(cx: float, cy: float, hx: float, hy: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    R = np.array([[c, -s], [s, c]])
    return corners @ R.T + np.array([cx, cy])


def _build_room(p, rng: np.random.Generator) -> tuple[list[_Body], float, float]:
    lx, ly = float(rng.uniform(2.7, 3.3)), float(rng.uniform(2.7, 3.3))
    bodies = []
    floor_rgba = [*(0.35 + 0.3 * rng.random(3)).tolist(), 1.0]
    uid = _box_body(p, [[lx, ly, 0.01]], [[0, 0, 0]], (0, 0, -0.01), 0.0, floor_rgba)
    bodies.append(_Body(uid, "floor", "box", True, True, kind="floor"))
    wall_rgba = [*(0.6 + 0.35 * rng.random(3)).tolist(), 1.0]
    h = 2.6
    for cx, cy, hx, hy in (
        (lx + 0.01, 0, 0.01, ly),
        (-lx - 0.01, 0, 0.01, ly),
        (0, ly + 0.01, lx, 0.01),
        (0, -ly - 0.01, lx, 0.01),
    ):
        uid = _box_body(p, [[hx, hy, h / 2]], [[0, 0, 0]], (cx, cy, h / 2), 0.0, wall_rgba)
        bodies.append(_Body(uid, "wall", "box", True, True, kind="wall"))
    return bodies, lx, ly


def _make_furniture(p, rng: np.random.Generator, kind: str, x: float, y: float, yaw: float) -> _Body:
    """One piece of furniture; its front (the open side of a shelf) faces along ``yaw``."""
    surf: tuple[tuple[float, np.ndarray], ...]
    if kind == "table":
        s = float(rng.uniform(0.55, 0.75))
        uid = p.loadURDF(
            "table/table.urdf",
            [x, y, 0],
            p.getQuaternionFromEuler([0, 0, yaw + math.pi / 2]),
            useFixedBase=True,
            globalScaling=s,
        )
        top = 0.625 * s
        surf = ((top, _rect(x, y, 0.72 * s, 0.47 * s, yaw + math.pi / 2)),)
        return _Body(uid, "table", "table/table.urdf", False, True, kind="furniture", surfaces=surf)
    rgba = _palette(rng)
    if kind == "cabinet":
        hx, hy, hz = (
            float(rng.uniform(0.25, 0.4)),
            float(rng.uniform(0.2, 0.3)),
            float(rng.uniform(0.25, 0.45)),
        )
        uid = _box_body(p, [[hy, hx, hz]], [[0, 0, hz]], (x, y, 0), yaw, rgba)
        surf = ((2 * hz, _rect(x, y, hy - 0.02, hx - 0.02, yaw)),)
        return _Body(uid, "cabinet", "box:cabinet", False, True, kind="furniture", surfaces=surf)
    # shelf: two sides, a back, a bottom, a top and 1-2 boards; local +x is the open front.
    w, d = float(rng.uniform(0.35, 0.5)), 0.17
    n_boards = int(rng.integers(2, 4))
    height = 0.38 * n_boards + 0.05
    t = 0.015
    half = [[d, t, height / 2], [d, t, height / 2], [t, w, height / 2]]
    offs = [[0, w - t, height / 2], [0, -w + t, height / 2], [-d + t, 0, height / 2]]
    levels = [0.04 + 0.38 * k for k in range(n_boards)] + [height - t]
    for z in levels:
        half.append([d, w, t])
        offs.append([0, 0, z])
    uid = _box_body(p, half, offs, (x, y, 0), yaw, rgba)
    surf = tuple(
        (
            z + t,
            _rect(x + math.cos(yaw) * 0.01, y + math.sin(yaw) * 0.01, d - 0.03, w - 2 * t - 0.02, yaw),
        )
        for z in levels
    )
    return _Body(uid, "shelf", "box:shelf", False, True, kind="furniture", surfaces=surf)


def _footprint_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    amin, amax = a.min(0) - margin, a.max(0) + margin
    bmin, bmax = b.min(0), b.max(0)
    return bool(np.all(amin < bmax) and np.all(bmin < amax))


def _build_scene(
    p, rng: np.random.Generator, n_objects: int | None, touching: float = 0.25
) -> tuple[list[_Body], float, float]:
    import pybullet_data

    p.setAdditionalSearchPath(pybullet_data.getDataPath())
    bodies, lx, ly = _build_room(p, rng)
    n_furn = int(rng.integers(2, 6))
    kinds = ["table", "shelf", *rng.choice(["table", "cabinet", "shelf"], size=n_furn - 2).tolist()]
    footprints: list[np.ndarray] = []
    az0 = float(rng.uniform(0, 2 * math.pi))
    for k, kind in enumerate(kinds):
        for _ in range(30):
            az = az0 + 2 * math.pi * k / n_furn + float(rng.uniform(-0.3, 0.3))
            r = float(rng.uniform(0.75, 1.25))
            x, y = r * math.cos(az), r * math.sin(az)
            yaw = az + float(rng.uniform(-0.25, 0.25))
            body = _make_furniture(p, rng, kind, x, y, yaw)
            lo, hi = p.getAABB(body.uid)
            fp = np.array([[lo[0], lo[1]], [hi[0], hi[1]]])
            if np.hypot(fp[:, 0], fp[:, 1]).max() < 1.9 and not any(
                _footprint_overlap(fp, f, 0.1) for f in footprints
            ):
                footprints.append(fp)
                bodies.append(body)
                break
            p.removeBody(body.uid)
    # Pictures on the walls (ATTACHED_TO).
    for _ in range(int(rng.integers(0, 3))):
        w = int(rng.integers(1, 5))
        wall = bodies[w]
        hw, hh = float(rng.uniform(0.2, 0.4)), float(rng.uniform(0.15, 0.3))
        zc = float(rng.uniform(1.2, 1.7))
        along = float(rng.uniform(-1.5, 1.5))
        if w in (1, 2):
            sx = 1 if w == 1 else -1
            pos, half = (sx * (lx - 0.01), along, zc), [[0.01, hw, hh]]
        else:
            sy = 1 if w == 3 else -1
            pos, half = (along, sy * (ly - 0.01), zc), [[hw, 0.01, hh]]
        uid = _box_body(p, half, [[0, 0, 0]], pos, 0.0, _palette(rng))
        bodies.append(_Body(uid, "picture", "box:picture", False, True, kind="picture", wall_uid=wall.uid))
    # Surfaces: furniture tops and boards, and the floor around the furniture.
    surfaces = [s for b in bodies if b.kind == "furniture" for s in b.surfaces]
    floor_rect = _rect(0.0, 0.0, 1.6, 1.6, 0.0)
    n_small = int(n_objects if n_objects is not None else rng.integers(10, 41))
    placed: list[tuple[_Body, np.ndarray, np.ndarray]] = []  # body, aabb min, aabb max
    for _ in range(n_small):
        if rng.random() < 0.12:
            k = int(rng.integers(0, _RANDOM_URDFS))
            asset = _Asset("toy", f"random_urdfs/{k:03d}/{k:03d}.urdf")
        else:
            asset = _SMALL_ASSETS[int(rng.integers(0, len(_SMALL_ASSETS)))]
        orn = p.getQuaternionFromEuler([0, 0, float(rng.uniform(0, 2 * math.pi))])
        uid = p.loadURDF(asset.urdf, [0, 0, 5], orn, globalScaling=asset.scale)
        if p.getDynamicsInfo(uid, -1)[0] <= 0:
            # Some assets (the tray) ship with mass 0, which pybullet treats as fixed in space.
            p.changeDynamics(uid, -1, mass=0.4)
        lo, hi = (np.asarray(v) for v in p.getAABB(uid))
        half_xy = (hi[:2] - lo[:2]) / 2
        ok = False
        for _attempt in range(20):
            stack_bases = [pl for pl in placed if pl[0].stackable or pl[0].container]
            roll = rng.random()
            beside = [pl for pl in placed if not pl[0].container]
            touch_base: _Body | None = None
            if touching > 0 and roll < touching and beside:
                # Against a placed object, on the same support: pushed into contact below.
                base = beside[int(rng.integers(0, len(beside)))]
                side = int(rng.integers(0, 4))
                axis = side // 2
                c = (base[1][:2] + base[2][:2]) / 2
                if side % 2 == 0:
                    c[axis] = base[2][axis] + half_xy[axis]
                else:
                    c[axis] = base[1][axis] - half_xy[axis]
                z = float(base[1][2]) - 0.003
                touch_base = base[0]
            else:
                # Rescaled so that touching=0 draws exactly what earlier versions drew.
                roll = (roll - touching) / (1 - touching)
            if touch_base is None:
                if roll < 0.25 and stack_bases:
                    base = stack_bases[int(rng.integers(0, len(stack_bases)))]
                    c = (base[1][:2] + base[2][:2]) / 2 + rng.uniform(-0.01, 0.01, 2)
                    z = float(base[2][2])
                elif roll < 0.85 and surfaces:
                    top, rect = surfaces[int(rng.integers(0, len(surfaces)))]
                    c = _sample_in_rect(rng, rect, float(half_xy.max()))
                    z = top
                else:
                    top, rect = 0.0, floor_rect
                    c = _sample_in_rect(rng, rect, float(half_xy.max()))
                    if any(
                        _footprint_overlap(np.array([c - half_xy, c + half_xy]), f, 0.05) for f in footprints
                    ):
                        continue
                    z = top
            if c is None:
                continue
            new_lo = np.array([c[0] - half_xy[0], c[1] - half_xy[1], z + 0.003])
            new_hi = new_lo + (hi - lo)
            if any(np.all(new_lo < q_hi) and np.all(q_lo < new_hi) for _, q_lo, q_hi in placed):
                continue
            pos0 = np.asarray(p.getBasePositionAndOrientation(uid)[0])
            p.resetBasePositionAndOrientation(uid, (pos0 + new_lo - lo).tolist(), orn)
            if touch_base is not None:
                _push_into_contact(p, uid, touch_base.uid, orn)
                new_lo, new_hi = (np.asarray(v) for v in p.getAABB(uid))
                others = [(q_lo, q_hi) for b, q_lo, q_hi in placed if b.uid != touch_base.uid]
                if any(np.all(new_lo < q_hi) and np.all(q_lo < new_hi) for q_lo, q_hi in others):
                    continue
            placed.append(
                (
                    _Body(
                        uid,
                        asset.class_name,
                        asset.urdf,
                        False,
                        False,
                        asset.flat,
                        asset.container,
                        asset.stackable,
                    ),
                    new_lo,
                    new_hi,
                )
            )
            ok = True
            break
        if not ok:
            p.removeBody(uid)
    p.setGravity(0, 0, -9.81)
    for _ in range(480):
        p.stepSimulation()
    kept = []
    for b, _, _ in placed:
        final = np.asarray(p.getBasePositionAndOrientation(b.uid)[0])
        if final[2] < -0.02 or abs(final[0]) > lx or abs(final[1]) > ly:
            p.removeBody(b.uid)
        else:
            kept.append(b)
    return [*bodies, *kept], lx, ly


def _push_into_contact(p, uid: int, other: int, orn) -> None:
    """Translate body ``uid`` along the closest-point direction until it touches ``other``."""
    for _ in range(3):
        cps = p.getClosestPoints(uid, other, 0.3)
        if not cps:
            return
        cp = min(cps, key=lambda c: c[8])
        if cp[8] <= 0.0005:
            return
        pos = np.asarray(p.getBasePositionAndOrientation(uid)[0])
        step = np.asarray(cp[6]) - np.asarray(cp[5])
        step[2] = 0.0  # stay on the support; the physics settles the height
        if np.linalg.norm(step) < 1e-6:
            return
        p.resetBasePositionAndOrientation(uid, (pos + step).tolist(), orn)


def _sample_in_rect(rng: np.random.Generator, rect: np.ndarray, margin: float) -> np.ndarray | None:
    o, ex, ey = rect[0], rect[1] - rect[0], rect[3] - rect[0]
    lx, ly = np.linalg.norm(ex), np.linalg.norm(ey)
    if lx <= 2 * margin or ly <= 2 * margin:
        return None
    a = rng.uniform(margin / lx, 1 - margin / lx)
    b = rng.uniform(margin / ly, 1 - margin / ly)
    return o + a * ex + b * ey


# ----------------------------------------------------------------------------------------------- points


@lru_cache(maxsize=64)
def _read_obj(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a Wavefront OBJ (polygons fanned into triangles)."""
    verts: list[list[float]] = []
    tris: list[list[int]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = []
                for tok in line.split()[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                tris.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _box_triangles(full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = full / 2
    v = np.array([[sx * h[0], sy * h[1], sz * h[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return v, f


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _body_triangles(p, uid: int) -> np.ndarray:
    """World-frame triangles (T, 3, 3) of a body's visual shapes."""
    pos, orn = p.getBasePositionAndOrientation(uid)
    # The base pose is the centre of mass; visual frames are relative to the URDF link frame, which is
    # offset from it by the local inertial frame (the teddy's and the duck's are not at the origin).
    info = p.getDynamicsInfo(uid, -1)
    T_com, T_inertial = np.eye(4), np.eye(4)
    T_com[:3, :3], T_com[:3, 3] = _quat_matrix(orn), pos
    T_inertial[:3, :3], T_inertial[:3, 3] = _quat_matrix(info[4]), info[3]
    T_link = T_com @ np.linalg.inv(T_inertial)
    R_b, t_b = T_link[:3, :3], T_link[:3, 3]
    out = []
    for vs in p.getVisualShapeData(uid):
        geom, dims, fname, lpos, lorn = vs[2], np.asarray(vs[3]), vs[4].decode(), vs[5], vs[6]
        if geom == p.GEOM_BOX:
            v, f = _box_triangles(dims)
        elif geom == p.GEOM_MESH and fname.endswith(".obj"):
            v, f = _read_obj(fname)
            v = v * dims
        else:
            continue
        v = v @ _quat_matrix(lorn).T + np.asarray(lpos)
        v = v @ R_b.T + t_b
        out.append(v[f])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def _sample_surface(tris: np.ndarray, rng: np.random.Generator, density: float, cap: int) -> np.ndarray:
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(area.sum())
    n = int(np.clip(total * density, 200, cap))
    if total <= 0:
        return np.zeros((0, 3), np.float32)
    idx = rng.choice(len(tris), size=n, p=area / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    pts = a[idx] + u[:, None] * (b[idx] - a[idx]) + v[:, None] * (c[idx] - a[idx])
    return pts.astype(np.float32)


# ----------------------------------------------------------------------------------------------- relations


def _relations(p, bodies: list[_Body], ids: dict[int, int]) -> list[tuple[int, str, int, str]]:
    p.performCollisionDetection()
    rels: list[tuple[int, str, int, str]] = []
    related: set[tuple[int, int]] = set()
    by_uid = {b.uid: b for b in bodies}
    floor = next(b for b in bodies if b.kind == "floor")

    def center(uid: int) -> np.ndarray:
        lo, hi = p.getAABB(uid)
        return (np.asarray(lo) + np.asarray(hi)) / 2

    def support(a: _Body, b: _Body) -> list | None:
        """Contacts in which ``b`` holds ``a`` from below (normal on b pointing up to a)."""
        cps = [c for c in p.getContactPoints(a.uid, b.uid) if c[8] < 0.004]
        if not cps:
            return None
        # contactNormalOnB points from B to A when A is the first body of the query.
        nz = np.array([c[7][2] for c in cps])
        zc = np.array([c[6][2] for c in cps])
        return [nz, zc, center(a.uid)[2]]

    for b in bodies:
        if b.kind == "furniture":
            rels.append((ids[b.uid], "STANDING_ON", ids[floor.uid], "static furniture placed on the floor"))
            related.add((min(ids[b.uid], ids[floor.uid]), max(ids[b.uid], ids[floor.uid])))
        if b.kind == "picture" and b.wall_uid is not None:
            rels.append((ids[b.uid], "ATTACHED_TO", ids[b.wall_uid], "static picture fixed to the wall"))
            related.add((min(ids[b.uid], ids[b.wall_uid]), max(ids[b.uid], ids[b.wall_uid])))
    uids = sorted(by_uid, key=lambda u: ids[u])
    for i, ua in enumerate(uids):
        for ub in uids[i + 1 :]:
            a, b = by_uid[ua], by_uid[ub]
            if a.static and b.static:
                continue
            key = (ids[ua], ids[ub])
            s_ab, s_ba = support(a, b), support(b, a)
            if s_ab is None and s_ba is None:
                continue
            done = False
            for sub, obj, s in ((a, b, s_ab), (b, a, s_ba)):
                if s is None or sub.background:
                    continue
                nz, zc, cz = s
                if cz <= zc.min():
                    continue
                if nz.max() > math.cos(math.radians(45)):
                    if obj.container and _centre_inside(p, sub.uid, obj.uid):
                        pred, rule = "INSIDE", "supported by a container, centre inside its box"
                    elif sub.flat:
                        pred, rule = "LYING_ON", "contact, above, support normal up, flat subject"
                    else:
                        pred, rule = "STANDING_ON", "contact, above, support normal up"
                elif nz.max() > 0.2:
                    pred, rule = "SUPPORTED_BY", "contact, above, inclined support normal"
                else:
                    continue
                rels.append((ids[sub.uid], pred, ids[obj.uid], rule))
                done = True
                break
            if not done and not (a.background and b.background):
                rels.append((key[0], "TOUCHING", key[1], "contact without support"))
            related.add(key)
    # CLOSE_BY between non-background objects that are near but unrelated.
    fg = [u for u in uids if not by_uid[u].background]
    for i, ua in enumerate(fg):
        for ub in fg[i + 1 :]:
            key = (ids[ua], ids[ub])
            if key in related:
                continue
            cps = p.getClosestPoints(ua, ub, _CLOSE_BY_M)
            if cps and min(c[8] for c in cps) > 0.004:
                rels.append((key[0], "CLOSE_BY", key[1], f"surface gap < {_CLOSE_BY_M} m, no contact"))
    return rels


def _centre_inside(p, inner: int, outer: int) -> bool:
    lo_i, hi_i = (np.asarray(v) for v in p.getAABB(inner))
    lo_o, hi_o = (np.asarray(v) for v in p.getAABB(outer))
    c = (lo_i + hi_i) / 2
    return bool(np.all(c[:2] > lo_o[:2]) and np.all(c[:2] < hi_o[:2]) and lo_i[2] < hi_o[2])


# ----------------------------------------------------------------------------------------------- camera


def intrinsics(width: int, height: int, fov_y_deg: float = 60.0) -> np.ndarray:
    """Pinhole K (OpenCV convention, pixel centres at integers) of the tiny renderer's images.

    The tiny renderer samples at pixel corners and flips rows, so its optical axis falls on
    (W/2, H/2 - 1) rather than the image centre ((W-1)/2, (H-1)/2); measured by back-projecting rendered
    depth onto the meshes (0.5 mm median error with this K, 2-3 mm at 320x240 with the centred one).
    """
    f = (height / 2) / math.tan(math.radians(fov_y_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2 - 1], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera: x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def trajectory(n: int, rng: np.random.Generator, lx: float, ly: float) -> list[np.ndarray]:
    """``n`` poses on one smooth orbit around the scene centre, varying in radius and height."""
    az0 = float(rng.uniform(0, 2 * math.pi))
    ph1, ph2, ph3 = (float(v) for v in rng.uniform(0, 2 * math.pi, 3))
    r_max = min(lx, ly) - 0.35
    poses = []
    for i in range(n):
        th = az0 + 2 * math.pi * i / max(n, 1)
        r = min(r_max, 2.45 + 0.2 * math.sin(2 * th + ph1))
        h = 1.35 + 0.3 * math.sin(3 * th + ph2)
        eye = np.array([r * math.cos(th), r * math.sin(th), h])
        reach = 0.45 + 0.25 * math.sin(2 * th + ph3)
        target = np.array([reach * math.cos(th), reach * math.sin(th), 0.45 + 0.15 * math.sin(th + ph3)])
        poses.append(look_at(eye, target))
    return poses


def _gl_view(T_world_cam: np.ndarray) -> list[float]:
    """pybullet's column-major OpenGL view matrix (camera looks down -z, y up) for an OpenCV pose."""
    T_gl_world = np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(T_world_cam)
    return T_gl_world.T.reshape(-1).tolist()


def _gl_projection(K: np.ndarray, width: int, height: int) -> list[float]:
    fy = K[1, 1]
    fov = 2 * math.degrees(math.atan((height / 2) / fy))
    import pybullet as p

    return list(p.computeProjectionMatrixFOV(fov, width / height, _NEAR, _FAR))


def render(
    p, T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int, *, shadows: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB (uint8), metric depth (float64, metres) and pybullet body uid per pixel (-1 = nothing)."""
    _, _, rgba, zbuf, seg = p.getCameraImage(
        width,
        height,
        _gl_view(T_world_cam),
        _gl_projection(K, width, height),
        renderer=p.ER_TINY_RENDERER,
        shadow=int(shadows),
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(height, width)
    # The buffer is OpenGL's normalised depth; invert the perspective mapping to get z in metres.
    depth = _FAR * _NEAR / (_FAR - (_FAR - _NEAR) * zbuf)
    seg = np.asarray(seg, dtype=np.int64).reshape(height, width)
    depth[seg < 0] = 0.0
    return np.ascontiguousarray(rgb), depth, seg


def _seen_in(
    pts: np.ndarray,
    owner: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    depth: np.ndarray,
    inst: np.ndarray,
) -> np.ndarray:
    """Which surface samples the noise-free frame shows.

    A sample is seen when the four pixels around its projection all show its own object and the depth
    there, interpolated bilinearly in inverse depth (exact on a plane, so slanted walls do not blur it), is
    within ``3 mm + 0.1 %`` of its own: not behind another face, not even the far face of a 2 cm wall.
    """
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    cam = (pts - t) @ R  # world -> camera: R^T (p - t)
    z = cam[:, 2]
    h, w = depth.shape
    out = np.zeros(len(pts), bool)
    idx = np.flatnonzero(z > 1e-3)
    u = K[0, 0] * cam[idx, 0] / z[idx] + K[0, 2]
    v = K[1, 1] * cam[idx, 1] / z[idx] + K[1, 2]
    inside = (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
    idx, u, v = idx[inside], u[inside], v[inside]
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    inv = np.zeros(len(idx))
    same = np.ones(len(idx), bool)
    for du, dv, wgt in (
        (0, 0, (1 - fu) * (1 - fv)),
        (1, 0, fu * (1 - fv)),
        (0, 1, (1 - fu) * fv),
        (1, 1, fu * fv),
    ):
        d = depth[v0 + dv, u0 + du]
        same &= (inst[v0 + dv, u0 + du] == owner[idx]) & (d > 0)
        inv += wgt / np.maximum(d, 1e-6)
    zi = z[idx]
    good = same & (np.abs(1.0 / np.maximum(inv, 1e-12) - zi) <= 0.003 + 0.001 * zi)
    out[idx[good]] = True
    return out


# ----------------------------------------------------------------------------------------------- noise


def _noisy_depth(depth: np.ndarray, level: int, rng: np.random.Generator) -> np.ndarray:
    if level <= 0:
        return depth
    d = depth.copy()
    valid = d > 0
    # Axial noise of structured-light sensors grows with the square of distance (Nguyen et al. 2012).
    sigma = level * (0.0012 + 0.0019 * np.square(np.maximum(d - 0.4, 0.0)))
    d[valid] += rng.normal(0.0, 1.0, int(valid.sum())) * sigma[valid]
    pad = np.pad(depth, 1, mode="edge")
    neigh = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    lo, hi = neigh.min(0), neigh.max(0)
    edge = valid & (hi - lo > 0.05)
    flying = edge & (rng.random(d.shape) < 0.15 * level)
    mix = rng.random(d.shape)
    d[flying] = (lo + mix * (hi - lo))[flying]
    missing = (rng.random(d.shape) < 0.005 * level) | (edge & ~flying & (rng.random(d.shape) < 0.1 * level))
    d[missing] = 0.0
    d[d > 10.0] = 0.0
    return d


def _jitter(T: np.ndarray, level: int, rng: np.random.Generator) -> np.ndarray:
    if level <= 0:
        return T
    rv = rng.normal(0.0, math.radians(0.15) * level, 3)
    angle = float(np.linalg.norm(rv))
    Kx = np.array([[0, -rv[2], rv[1]], [rv[2], 0, -rv[0]], [-rv[1], rv[0], 0]]) / max(angle, 1e-12)
    R = np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = rng.normal(0.0, 0.003 * level, 3)
    return T @ D


# ----------------------------------------------------------------------------------------------- writing


def _rows(T: np.ndarray) -> list[list[float]]:
    return [[round(float(v), 7) for v in row] for row in T]


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` without the wall-clock time stamps zip entries get, so files are reproducible."""
    import io

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    if img.ndim == 3:
        img = img[:, :, ::-1]
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise InvalidInput(f"{path}: cannot write image")


def _dump(path: Path, obj: object) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")


def generate(
    out_dir: str | Path,
    *,
    seed: int,
    frames: int,
    width: int = 640,
    height: int = 480,
    noise: int = 0,
    n_objects: int | None = None,
    point_density: float = 40000.0,
    max_points: int = 20000,
    shadows: bool = False,
    touching: float = 0.25,
    preview: bool = False,
) -> Path:
    """Generate one scene and its sequence into ``out_dir`` (layout in the module docstring).

    Args:
        out_dir: created if missing; existing files of the layout are overwritten.
        seed: fixes the scene, the trajectory and the noise.
        frames: number of frames along the orbit.
        width: image width in pixels.
        height: image height in pixels.
        noise: 0 (exact) to 3: depth noise, flying pixels, missing depth, pose jitter.
        n_objects: small objects to try to place (default: 10 to 40, drawn from the seed).
        point_density: ground-truth surface samples per square metre.
        max_points: cap on the samples per object (floor and walls hit it).
        shadows: render cast shadows (about 3x slower with the tiny renderer).
        touching: probability that a small object is placed against one placed before (0 reproduces
            sequences of earlier versions, such as the committed sample).
        preview: also write ``preview.png``.

    Returns:
        ``out_dir`` as a path.
    """
    import pybullet as p_mod

    if frames < 1:
        raise InvalidInput(f"frames must be >= 1, got {frames}")
    if not 0 <= noise <= 3:
        raise InvalidInput(f"noise must be 0, 1, 2 or 3, got {noise}")
    if width < 16 or height < 16:
        raise InvalidInput(f"image size must be at least 16x16, got {width}x{height}")
    out = Path(out_dir)
    for sub in ("rgb", "depth", "instances", "gt"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cid = p_mod.connect(p_mod.DIRECT)
    try:
        p = _Client(p_mod, cid)
        bodies, lx, ly = _build_scene(p, rng, n_objects, touching)
        ids = {b.uid: k + 1 for k, b in enumerate(bodies)}
        relations = _relations(p, bodies, ids)
        pts_rng = np.random.default_rng([seed, 2])
        objects, points = _ground_truth_objects(p, bodies, ids, pts_rng, point_density, max_points)
        _dump(
            out / "gt" / "relations.json",
            [{"subject": s, "predicate": pr, "object": o, "rule": r} for s, pr, o, r in relations],
        )
        K = intrinsics(width, height)
        poses = trajectory(frames, np.random.default_rng([seed, 1]), lx, ly)
        noise_rng = np.random.default_rng([seed, 3])
        rows, sheet, frames_visible, max_pixels, seen = _render_sequence(
            p, out, poses, K, width, height, ids, bodies, objects, points, noise, noise_rng, shadows, preview
        )
        _dump(out / "frames.json", rows)
        _write_ground_truth(out, objects, points, seen, frames_visible, max_pixels)
        _dump(out / "gt" / "poses.json", [{"index": i, "pose": _rows(T)} for i, T in enumerate(poses)])
        sizes = {"frames": frames, "width": width, "height": height, "n_objects": len(objects)}
        _dump(out / "meta.json", _meta(seed, noise, shadows, touching, K, **sizes))
        if preview:
            _write_png(out / "preview.png", contact_sheet(sheet))
    finally:
        p_mod.disconnect(cid)
    return out


def _meta(
    seed: int,
    noise: int,
    shadows: bool,
    touching: float,
    K: np.ndarray,
    *,
    frames: int,
    width: int,
    height: int,
    n_objects: int,
) -> dict[str, Any]:
    """``meta.json``: how the sequence was made (keys in this order)."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "seed": seed,
        "frames": frames,
        "width": width,
        "height": height,
        "noise": noise,
        "shadows": shadows,
        "touching": touching,
        "depth_scale": DEPTH_SCALE,
        "K": _rows(K),
        "background_classes": list(BACKGROUND_CLASSES),
        "n_objects": n_objects,
    }


def _write_ground_truth(
    out: Path,
    objects: list[dict[str, Any]],
    points: dict[str, np.ndarray],
    seen: np.ndarray,
    frames_visible: np.ndarray,
    max_pixels: np.ndarray,
) -> None:
    """``gt/points.npz`` (surface samples and which a frame sees) and ``gt/objects.json`` with visibility."""
    offsets = np.cumsum([0] + [len(points[f"obj_{o['id']}"]) for o in objects])
    for k, o in enumerate(objects):
        points[f"vis_{o['id']}"] = seen[offsets[k] : offsets[k + 1]]
    _write_npz(out / "gt" / "points.npz", points)
    for o in objects:
        o["frames_visible"] = int(frames_visible[o["id"]])
        o["max_pixels"] = int(max_pixels[o["id"]])
    _dump(out / "gt" / "objects.json", objects)


def _ground_truth_objects(
    p: Any, bodies: list[_Body], ids: dict[int, int], rng: np.random.Generator, density: float, cap: int
) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """Each body's ground-truth record and surface samples (``obj_<id>``), in body order."""
    objects: list[dict[str, Any]] = []
    points: dict[str, np.ndarray] = {}
    for b in bodies:
        pts = _sample_surface(_body_triangles(p, b.uid), rng, density, cap)
        lo, hi = p.getAABB(b.uid)
        pos, orn = p.getBasePositionAndOrientation(b.uid)
        oid = ids[b.uid]
        points[f"obj_{oid}"] = pts
        objects.append(
            {
                "id": oid,
                "class_name": b.class_name,
                "asset": b.asset,
                "background": b.background,
                "bbox_min": [round(float(v), 6) for v in lo],
                "bbox_max": [round(float(v), 6) for v in hi],
                "position": [round(float(v), 6) for v in pos],
                "orientation_xyzw": [round(float(v), 6) for v in orn],
                "n_points": len(pts),
            }
        )
    return objects, points


def _render_sequence(
    p: Any,
    out: Path,
    poses: list[np.ndarray],
    K: np.ndarray,
    width: int,
    height: int,
    ids: dict[int, int],
    bodies: list[_Body],
    objects: list[dict[str, Any]],
    points: dict[str, np.ndarray],
    noise: int,
    noise_rng: np.random.Generator,
    shadows: bool,
    preview: bool,
) -> tuple[list[dict[str, Any]], list[Any], np.ndarray, np.ndarray, np.ndarray]:
    """Render and write every frame (rgb, noisy depth, instances); returns the frames.json rows, the preview
    sheet, per object the frames it shows in and its most pixels, and per ground-truth point whether a frame
    sees it."""
    lut_size = max(ids) + 2
    lut = np.zeros(lut_size, dtype=np.uint16)
    for uid, oid in ids.items():
        lut[uid + 1] = oid
    rows, sheet = [], []
    n_ids = len(bodies) + 1
    frames_visible = np.zeros(n_ids, np.int64)
    max_pixels = np.zeros(n_ids, np.int64)
    all_pts = np.concatenate([points[f"obj_{o['id']}"] for o in objects]).astype(np.float64)
    all_own = np.concatenate([np.full(len(points[f"obj_{o['id']}"]), o["id"]) for o in objects])
    seen = np.zeros(len(all_pts), bool)
    for i, T in enumerate(poses):
        rgb, depth, seg = render(p, T, K, width, height, shadows=shadows)
        inst = lut[np.clip(seg + 1, 0, lut_size - 1)]
        px = np.bincount(inst.ravel(), minlength=n_ids)[:n_ids]
        frames_visible += px > 0
        max_pixels = np.maximum(max_pixels, px)
        seen |= _seen_in(all_pts, all_own, T, K, depth, inst)
        d_noisy = _noisy_depth(depth, noise, noise_rng)
        T_rec = _jitter(T, noise, noise_rng)
        depth_mm = np.clip(np.round(d_noisy * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        name = f"{i:06d}.png"
        _write_png(out / "rgb" / name, rgb)
        _write_png(out / "depth" / name, depth_mm)
        _write_png(out / "instances" / name, inst)
        rows.append(
            {
                "index": i,
                "timestamp": round(i / _FPS, 6),
                "pose": _rows(T_rec),
                "rgb": f"rgb/{name}",
                "depth": f"depth/{name}",
                "instances": f"instances/{name}",
            }
        )
        if preview:
            sheet.append((rgb, depth_mm, inst))
    return rows, sheet, frames_visible, max_pixels, seen


_CLIENTLESS = frozenset({"getQuaternionFromEuler", "computeProjectionMatrixFOV", "computeViewMatrix"})


class _Client:
    """The pybullet module bound to one physics client, so generation never touches the default client."""

    def __init__(self, module, cid: int) -> None:
        self._m, self._cid = module, cid

    def __getattr__(self, name: str):
        attr = getattr(self._m, name)
        if callable(attr) and name not in _CLIENTLESS:

            def bound(*args, **kwargs):
                return attr(*args, physicsClientId=self._cid, **kwargs)

            return bound
        return attr


def _instance_colours(inst: np.ndarray) -> np.ndarray:
    ids = inst.astype(np.uint32)
    # A fixed integer hash gives each id a stable, well-spread colour.
    h = (ids * np.uint32(2654435761)) & np.uint32(0xFFFFFF)
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], axis=-1).astype(np.uint8)
    rgb[ids == 0] = 0
    return rgb


def contact_sheet(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], max_rows: int = 4) -> np.ndarray:
    """Rows of (RGB, depth colour map, instance colours) for up to ``max_rows`` evenly spread frames."""
    import cv2

    if not frames:
        raise InvalidInput("no frames for the contact sheet")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(max_rows, len(frames))).round().astype(int))
    rows = []
    for k in pick:
        rgb, depth_mm, inst = frames[int(k)]
        d = depth_mm.astype(np.float32)
        valid = d > 0
        scale = float(d[valid].max()) if valid.any() else 1.0
        cm = cv2.applyColorMap(np.clip(d / scale * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)[
            :, :, ::-1
        ]
        cm[~valid] = 0
        rows.append(np.concatenate([rgb, cm, _instance_colours(inst)], axis=1))
    return np.concatenate(rows, axis=0)


# ----------------------------------------------------------------------------------------------- rotated world


def kinect_fusion_world(sequence: str | Path) -> Float[np.ndarray, "4 4"]:
    """The rigid transform that re-expresses a sequence in the frame of its first camera (a KinectFusion-style
    world: origin at the first camera, up near its ``-y``): ``inv(T_world_cam of frame 0)``."""
    rows = _read_json(Path(sequence) / "frames.json")
    return np.linalg.inv(np.asarray(rows[0]["pose"], np.float64))


def transform_world(src: str | Path, dst: str | Path, T_new_old: Float[np.ndarray, "4 4"]) -> Path:
    """Write a generated sequence whose world frame is moved by the rigid ``T_new_old`` (new <- old world).

    Every pose (``frames.json``, ``gt/poses.json``) becomes ``T_new_old @ pose`` and the ground truth (surface
    samples, boxes, positions and orientations) is moved with it; images, instance masks, visibility and
    relations are the same (the camera sees the same scene). ``meta.json`` records ``world_transform`` (the
    composition with any earlier one) and ``up`` (the old world's up moved, +z for a fresh sequence), which
    ``SimSource.up`` reports, so ``mapping.up``'s default (the source's) follows the rotation. The image folders
    of ``dst`` link to ``src``'s. Boxes are the axis-aligned boxes of the moved boxes' corners (equal to the
    moved boxes for rotations that permute axes, a little larger otherwise).

    Raises:
        InvalidInput: ``T_new_old`` is not a rigid transform, or ``src`` is not a generated sequence.
    """
    from scipy.spatial.transform import Rotation

    T = check_pose(np.asarray(T_new_old, np.float64), "world transform")
    R, t = T[:3, :3], T[:3, 3]
    src, out = Path(src), Path(dst)
    meta = _read_json(src / "meta.json")
    if meta.get("format") != FORMAT_NAME:
        raise InvalidInput(f"{src}/meta.json: not a sequence written by `ssg sim`")
    (out / "gt").mkdir(parents=True, exist_ok=True)
    for sub in ("rgb", "depth", "instances"):
        link = out / sub
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to((src / sub).resolve(), target_is_directory=True)
    frames = _read_json(src / "frames.json")
    for r in frames:
        r["pose"] = _rows(T @ np.asarray(r["pose"], np.float64))
    _dump(out / "frames.json", frames)
    poses = _read_json(src / "gt" / "poses.json")
    for r in poses:
        r["pose"] = _rows(T @ np.asarray(r["pose"], np.float64))
    _dump(out / "gt" / "poses.json", poses)
    with np.load(src / "gt" / "points.npz") as npz:
        arrays = {k: np.asarray(npz[k]) for k in npz.files}
    for k, v in arrays.items():
        if k.startswith("obj_"):
            arrays[k] = (v.astype(np.float64) @ R.T + t).astype(np.float32)
    _write_npz(out / "gt" / "points.npz", arrays)
    objects = _read_json(src / "gt" / "objects.json")
    for o in objects:
        lo, hi = np.asarray(o["bbox_min"], np.float64), np.asarray(o["bbox_max"], np.float64)
        corners = np.array([[(lo, hi)[(k >> d) & 1][d] for d in range(3)] for k in range(8)]) @ R.T + t
        o["bbox_min"] = [round(float(v), 6) for v in corners.min(axis=0)]
        o["bbox_max"] = [round(float(v), 6) for v in corners.max(axis=0)]
        o["position"] = [round(float(v), 6) for v in R @ np.asarray(o["position"], np.float64) + t]
        q = (Rotation.from_matrix(R) * Rotation.from_quat(o["orientation_xyzw"])).as_quat()
        o["orientation_xyzw"] = [round(float(v), 6) for v in q]
    _dump(out / "gt" / "objects.json", objects)
    _dump(out / "gt" / "relations.json", _read_json(src / "gt" / "relations.json"))
    before = np.asarray(meta.get("world_transform", np.eye(4)), np.float64)
    meta["world_transform"] = _rows(T @ before)
    meta["up"] = [round(float(v), 7) for v in R @ np.asarray(meta.get("up", (0.0, 0.0, 1.0)), np.float64)]
    _dump(out / "meta.json", meta)
    return out
