"""A generated sequence whose world frame is rotated gives the predicates of the unrotated one, through perception.

The committed sample (seed 7, 8 frames, 320x240) is re-expressed by ``transform_world`` in a KinectFusion-like
world (+z up becomes -y up: a rotation that permutes axes, so the voxel grid is the same grid and the oracle
preset must give exactly the same triplets) and run through the full pipeline and the mapper, with the known up
given and with ``mapping.up = "auto"``. Triplets are compared as (subject ground-truth id, predicate, object
ground-truth id) through ``ssg eval``'s one-to-one matching.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.eval.report import evaluate_map
from service.mapping.config import MappingConfig
from service.mapping.mapper import Mapper
from service.mapping.up_axis import resolve_up
from service.pipeline.config import preset
from service.pipeline.pipeline import Pipeline
from service.records import MapSpec
from service.sources.sim import SimSource, load_ground_truth, transform_world

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
KF = np.array([[1, 0, 0, 0.0], [0, 0, -1, 0.0], [0, 1, 0, 0.0], [0, 0, 0, 1]], np.float64)
"""World +z -> -y (the up of a camera held level in a KinectFusion-style frame)."""


def _pipeline(name: str, axis: object) -> Pipeline:
    cfg = preset(name)
    return Pipeline.from_config(
        cfg.model_copy(update={"support_split": cfg.support_split.model_copy(update={"up": axis})})
    )


def _triplets(seq: Path, graphs: list, spec: MapSpec, axis: object) -> set[tuple[object, str, object]]:
    """Map the local graphs of ``seq`` along ``axis`` and name each predicate by ground-truth ids."""
    from service.bench.mapping import _Obj, history_voxels

    mapper = Mapper(spec, MappingConfig(up=axis))
    deltas = [mapper.integrate(g) for g in graphs]
    state = mapper.state()
    assert state.up is not None and state.up.source == ("estimated" if axis == "auto" else "given")
    vox = history_voxels(deltas, [o.id for o in state.objects])
    objs = [_Obj(o.id, vox[o.id], o.semantic) for o in state.objects]
    rep = evaluate_map(objs, state.predicates, load_ground_truth(seq), spec.voxel_size)
    gt = dict(rep.object_to_gt)
    return {
        (gt[p.subject], p.predicate, gt[p.object])
        for p in state.predicates
        if p.subject in gt and p.object in gt
    }


def _run(seq: Path, name: str, up: object, pipe: Pipeline | None = None) -> set[tuple[object, str, object]]:
    """``seq`` through preset ``name``'s pipeline and the mapper, the support split and the mapper along
    ``up`` (None: the source's, as ``ssg map`` resolves it)."""
    src = SimSource(seq)
    axis = resolve_up(up, src)  # type: ignore[arg-type]
    pipe = pipe or _pipeline(name, axis)
    spec = MapSpec(f"rot-{name}", pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size)
    return _triplets(seq, [pipe.process(f) for f in src], spec, axis)


@pytest.fixture(scope="module")
def rotated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = transform_world(SAMPLE, tmp_path_factory.mktemp("kf") / "seq", KF)
    assert SimSource(out).up == pytest.approx((0.0, -1.0, 0.0))
    return out


def test_transform_world_moves_poses_and_ground_truth_together(rotated: Path) -> None:
    a, b = list(SimSource(SAMPLE)), list(SimSource(rotated))
    assert np.allclose(b[3].T_world_cam, KF @ a[3].T_world_cam)
    assert np.array_equal(a[3].depth, b[3].depth) and np.array_equal(a[3].instances, b[3].instances)
    ga, gb = load_ground_truth(SAMPLE), load_ground_truth(rotated)
    assert [r.__dict__ for r in ga.relations] == [r.__dict__ for r in gb.relations]
    for oa, ob in zip(ga.objects, gb.objects, strict=True):
        assert np.allclose(ob.points, oa.points @ KF[:3, :3].T, atol=1e-6)
        assert np.allclose(
            ob.bbox_min, np.minimum(*(KF[:3, :3] @ np.c_[oa.bbox_min, oa.bbox_max]).T), atol=1e-6
        )


def test_oracle_preset_gives_the_same_triplets_in_a_rotated_world(rotated: Path) -> None:
    # The oracle preset has no support split: one pipeline perceives both worlds (the models load once).
    pipe = _pipeline("oracle", None)
    base = _run(SAMPLE, "oracle", None, pipe)
    assert len(base) >= 5
    src = SimSource(rotated)
    graphs = [pipe.process(f) for f in src]
    spec = MapSpec("rot-oracle", pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size)
    assert _triplets(rotated, graphs, spec, src.up) == base  # the source's up: the rotated -y, given
    assert _triplets(rotated, graphs, spec, "auto") == base
    assert _triplets(rotated, graphs, spec, (0.0, 0.0, 1.0)) != base  # +z is wrong here, and it shows


@pytest.mark.slow
def test_offline_preset_recovers_as_many_triplets_in_a_rotated_world(rotated: Path) -> None:
    """Not the same set: the offline pipeline orders points and cells by their world coordinates (DBSCAN, the
    mapper's samples), a permuted world orders them otherwise, and on 8 frames its fragments and rules are
    sensitive to that (the unrotated run itself changes 4 of its 5-7 triplets between up = +z and "auto").
    What must hold is the quality: as many ground-truth triplets recovered, within 2."""
    gt = {(r.subject_id, r.predicate, r.object_id) for r in load_ground_truth(SAMPLE).relations}
    base = len(_run(SAMPLE, "offline", None) & gt)
    assert base >= 2
    for up in (None, "auto"):
        assert abs(len(_run(rotated, "offline", up) & gt) - base) <= 2, up
