"""The public object views are read from the store's records, and the OpenAPI says which fields are always there."""

from __future__ import annotations

import numpy as np

from service.api import models, views
from service.store.models import ExportedObject, ObjectSummary

SUMMARY = ObjectSummary(
    id="m:O3",
    first_frame=1,
    last_frame=4,
    n_obs=3,
    centroid=(0.5, 1.0, 0.25),
    bbox_min=(0.0, 0.5, 0.0),
    bbox_max=(1.0, 1.5, 0.5),
    n_voxels=12,
)


def test_object_public_is_the_summary_field_for_field() -> None:
    assert views.object_public(SUMMARY).model_dump() == {
        "id": "m:O3",
        "first_frame": 1,
        "last_frame": 4,
        "retired_frame": None,
        "n_obs": 3,
        "centroid": [0.5, 1.0, 0.25],
        "bbox_min": [0.0, 0.5, 0.0],
        "bbox_max": [1.0, 1.5, 0.5],
        "n_voxels": 12,
        "distance": None,
    }


def test_export_object_decodes_the_voxel_array_into_cells() -> None:
    o = ExportedObject(
        id="m:O1",
        first_frame=0,
        last_frame=2,
        n_obs=2,
        centroid=(0.0, 0.0, 0.0),
        bbox_min=(-1.0, -1.0, -1.0),
        bbox_max=(1.0, 1.0, 1.0),
        descriptor=tuple(float(i) for i in range(11)),
        voxels=np.array([[1, 2, 3], [-4, 5, 6]], np.int32),
        embedding=(0.6, 0.8),
    )
    out = models.ExportObject.model_validate(o)
    assert out.voxels == [[1, 2, 3], [-4, 5, 6]] and out.embedding == [0.6, 0.8] and out.n_obs == 2


def test_openapi_marks_the_always_present_object_fields_required(client) -> None:
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    assert set(schemas["ObjectPublic"]["required"]) == {
        "id",
        "first_frame",
        "last_frame",
        "n_obs",
        "centroid",
        "bbox_min",
        "bbox_max",
        "n_voxels",
    }
    assert "distance" not in schemas["ObjectPublic"]["required"]
    assert set(schemas["ExportObject"]["required"]) >= {"id", "voxels", "embedding", "descriptor"}
    assert set(schemas["Geometry"]["required"]) == {
        "centroid",
        "bbox_min",
        "bbox_max",
        "extent",
        "descriptor",
        "n_voxels",
    }
