"""The generator: determinism, ground-truth consistency, and that depth + K + pose land on the objects."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.errors import InvalidInput
from service.records import PREDICATES
from service.sources import open_source
from service.sources.sim import SimSource, generate, load_ground_truth

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
# The exact command that wrote tests/data/sample (`ssg sim` with these options).
SAMPLE_ARGS = {
    "seed": 7,
    "frames": 8,
    "width": 320,
    "height": 240,
    "n_objects": 12,
    "point_density": 15000.0,
    "max_points": 3000,
    "shadows": True,
    "touching": 0.0,
}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_committed_sample_regenerates_byte_for_byte(tmp_path: Path) -> None:
    generate(tmp_path / "s", **SAMPLE_ARGS)
    committed, fresh = _files(SAMPLE), _files(tmp_path / "s")
    assert sorted(committed) == sorted(fresh)
    differing = [k for k in committed if committed[k] != fresh[k]]
    assert differing == []
    assert sum(len(v) for v in committed.values()) < 2 * 1024 * 1024


def test_same_seed_gives_identical_files_and_another_seed_does_not(tmp_path: Path) -> None:
    kw = {"frames": 3, "width": 96, "height": 72, "noise": 2, "n_objects": 10, "max_points": 2000}
    a, b, c = (generate(tmp_path / n, seed=s, **kw) for n, s in (("a", 3), ("b", 3), ("c", 4)))
    assert _files(a) == _files(b)
    fa, fc = _files(a), _files(c)
    assert fa["gt/objects.json"] != fc["gt/objects.json"]


def test_noise_changes_measurements_but_not_the_scene(tmp_path: Path) -> None:
    kw = {"seed": 5, "frames": 2, "width": 96, "height": 72, "n_objects": 10, "max_points": 2000}
    clean, noisy = generate(tmp_path / "clean", noise=0, **kw), generate(tmp_path / "noisy", noise=3, **kw)
    assert (clean / "gt/objects.json").read_bytes() == (noisy / "gt/objects.json").read_bytes()
    assert (clean / "gt/relations.json").read_bytes() == (noisy / "gt/relations.json").read_bytes()
    fc, fn = next(iter(SimSource(clean))), next(iter(SimSource(noisy)))
    valid = (fc.depth > 0) & (fn.depth > 0)
    err = np.abs(fc.depth[valid] - fn.depth[valid])
    assert 0.001 < float(np.median(err)) < 0.05
    assert (fn.depth == 0).sum() > (fc.depth == 0).sum()
    assert not np.allclose(fc.T_world_cam, fn.T_world_cam)
    assert np.allclose(fc.T_world_cam, fn.T_world_cam, atol=0.05)


def test_sample_instance_ids_match_the_object_table() -> None:
    gt = load_ground_truth(SAMPLE)
    ids = {o.id for o in gt.objects}
    assert ids == set(range(1, len(ids) + 1))
    assert {o.class_name for o in gt.objects if o.background} == {"floor", "wall"}
    seen: set[int] = set()
    for frame in open_source(f"sim:{SAMPLE}"):
        assert frame.instances is not None and frame.instances.shape == frame.depth.shape
        present = set(np.unique(frame.instances).tolist()) - {0}
        assert present <= ids
        seen |= present
        # Every pixel with depth belongs to an instance and vice versa (noise-free sample).
        assert np.array_equal(frame.depth > 0, frame.instances > 0)
    foreground = {o.id for o in gt.objects if not o.background}
    assert len(seen & foreground) >= 0.8 * len(foreground)
    assert len(gt.objects) - 5 >= 10


def test_relations_are_valid_and_support_pairs_are_in_contact(tmp_path: Path) -> None:
    out = generate(
        tmp_path / "c",
        seed=11,
        frames=1,
        width=64,
        height=48,
        n_objects=20,
        point_density=200000.0,
        max_points=100000,
    )
    gt = load_ground_truth(out)
    rels = gt.relations
    assert all(r.predicate in PREDICATES and r.rule for r in rels)
    on = [r for r in rels if r.predicate in ("STANDING_ON", "LYING_ON", "INSIDE")]
    assert len(on) >= 10
    for r in on:
        sub, obj = gt.by_id(r.subject_id), gt.by_id(r.object_id)
        if obj.class_name == "floor":
            assert abs(float(sub.points[:, 2].min())) < 0.01, r
            continue
        d, j = cKDTree(obj.points).query(sub.points)
        assert float(d.min()) < 0.01, (r, float(d.min()))
        # The subject is above the place where it touches its support.
        assert float(sub.points[:, 2].mean()) > float(obj.points[j[d < 0.01], 2].mean()) - 1e-3, r
    touching = [r for r in rels if r.predicate in ("TOUCHING", "SUPPORTED_BY")]
    assert touching, "placing objects against each other makes some touch"
    for r in touching:
        sub, obj = gt.by_id(r.subject_id), gt.by_id(r.object_id)
        d, _ = cKDTree(obj.points).query(sub.points)
        assert float(d.min()) < 0.01, (r, float(d.min()))
    fg = {o.id for o in gt.objects if not o.background}
    furniture_on_floor = [
        r
        for r in rels
        if r.object_id == 1 and gt.by_id(r.subject_id).class_name in ("table", "shelf", "cabinet")
    ]
    assert len(furniture_on_floor) >= 2
    # Every small object rests on something (or lies on / is inside / leans on it).
    small = {
        o.id
        for o in gt.objects
        if o.class_name not in ("floor", "wall", "table", "shelf", "cabinet", "picture")
    }
    supported = {
        r.subject_id for r in rels if r.predicate in ("STANDING_ON", "LYING_ON", "INSIDE", "SUPPORTED_BY")
    }
    assert len(small & supported) >= 0.9 * len(small)
    assert {r.subject_id for r in rels if r.predicate == "CLOSE_BY"} <= fg


def test_back_projection_lands_on_ground_truth_points(tmp_path: Path) -> None:
    out = generate(
        tmp_path / "bp",
        seed=3,
        frames=3,
        width=160,
        height=120,
        n_objects=15,
        point_density=400000.0,
        max_points=60000,
    )
    gt = load_ground_truth(out)
    small = {o.id: cKDTree(o.points) for o in gt.objects if o.points.shape[0] < 60000 and not o.background}
    checked = 0
    for f in SimSource(out):
        v, u = np.nonzero(f.depth > 0)
        z = f.depth[v, u].astype(np.float64)
        pc = np.stack(
            [(u - f.K[0, 2]) * z / f.K[0, 0], (v - f.K[1, 2]) * z / f.K[1, 1], z, np.ones_like(z)], 1
        )
        pw = (pc @ f.T_world_cam.T)[:, :3]
        ids = f.instances[v, u]
        for oid, tree in small.items():
            m = ids == oid
            if m.sum() < 20:
                continue
            d, _ = tree.query(pw[m])
            assert float(np.median(d)) < 0.002, (oid, float(np.median(d)))
            assert float(np.percentile(d, 90)) < 0.005, (oid, float(np.percentile(d, 90)))
            checked += 1
    assert checked >= 5


def test_preview_is_a_contact_sheet(tmp_path: Path) -> None:
    import cv2

    out = generate(
        tmp_path / "p", seed=1, frames=5, width=64, height=48, n_objects=10, max_points=500, preview=True
    )
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet.shape == (4 * 48, 3 * 64, 3)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == 5 and meta["format"] == "ssg-sim"


def test_generator_rejects_bad_options(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="noise"):
        generate(tmp_path, seed=0, frames=2, noise=4)
    with pytest.raises(InvalidInput, match="frames"):
        generate(tmp_path, seed=0, frames=0)


def test_orbit_is_smooth_and_sees_every_object_several_times(tmp_path: Path) -> None:
    out = generate(tmp_path / "v", seed=2, frames=16, width=320, height=240, max_points=500)
    gt = load_ground_truth(out)
    fg = {o.id for o in gt.objects if not o.background}
    seen = dict.fromkeys(fg, 0)
    poses = []
    for f in SimSource(out):
        ids, counts = np.unique(f.instances, return_counts=True)
        for i, n in zip(ids.tolist(), counts.tolist(), strict=True):
            if i in seen and n >= 10:
                seen[i] += 1
        poses.append(f.T_world_cam)
    # Objects on low shelf boards under other objects hide from most of the orbit; nearly all do not.
    assert sum(v >= 2 for v in seen.values()) >= 0.9 * len(seen), seen
    assert all(o.frames_visible >= 2 for o in gt.objects), [(o.id, o.frames_visible) for o in gt.objects]
    steps = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in itertools.pairwise(poses)]
    assert max(steps) < 1.2 and max(steps) / min(steps) < 2.0
    heights = [T[2, 3] for T in poses]
    assert max(heights) - min(heights) > 0.3  # several heights


def test_visibility_marks_the_faces_no_frame_can_see() -> None:
    gt = load_ground_truth(SAMPLE)
    floor = next(o for o in gt.objects if o.class_name == "floor")
    assert floor.seen is not None and floor.seen.shape == (len(floor.points),)
    z = floor.points[:, 2]
    # The floor's underside is never seen; its top is, where no furniture stands and the orbit looks.
    assert not floor.seen[z < z.min() + 0.002].any()
    assert floor.seen[z > z.max() - 0.002].mean() > 0.5
    for wall in (o for o in gt.objects if o.class_name == "wall"):
        axis = int(np.argmin(np.ptp(wall.points, axis=0)))
        c = wall.points[:, axis]
        # The room is centred on the origin: the face nearer to it is the inside one.
        inner_lo = abs(c.min()) < abs(c.max())
        inner = np.abs(c - (c.min() if inner_lo else c.max())) < 0.002
        outer = np.abs(c - (c.max() if inner_lo else c.min())) < 0.002
        assert not wall.seen[outer].any()
        assert wall.seen[inner].any()
    assert all(len(o.seen_points) == int(o.seen.sum()) for o in gt.objects if o.seen is not None)


def test_visibility_flags_that_do_not_match_the_points_are_refused(tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "gt"
    shutil.copytree(SAMPLE / "gt", bad)
    with np.load(bad / "points.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    key = next(k for k in arrays if k.startswith("vis_"))
    arrays[key] = arrays[key][:-1]
    np.savez(bad / "points.npz", **arrays)
    with pytest.raises(InvalidInput, match=key):
        load_ground_truth(tmp_path)
    # Without any visibility flags (sequences written before they existed) every sample counts as seen.
    np.savez(bad / "points.npz", **{k: v for k, v in arrays.items() if k.startswith("obj_")})
    gt = load_ground_truth(tmp_path)
    assert all(o.seen is None and len(o.seen_points) == len(o.points) for o in gt.objects)
