"""The public object views are read from the store's records, and the OpenAPI says which fields are always there."""

from __future__ import annotations

import dataclasses

import numpy as np

from service.api import models, views
from service.records import ObjectDescription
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
        "retired_reason": None,
        "n_obs": 3,
        "centroid": [0.5, 1.0, 0.25],
        "bbox_min": [0.0, 0.5, 0.0],
        "bbox_max": [1.0, 1.5, 0.5],
        "n_voxels": 12,
        "distance": None,
        "label": None,
        "label_score": None,
        "labels": [],
        "vocabulary": None,
        "kind": None,
        "size": None,
        "height": None,
        "bottom": None,
        "top": None,
    }


def test_object_public_says_when_and_why_a_retired_object_left_the_map() -> None:
    out = views.object_public(
        dataclasses.replace(SUMMARY, retired_frame=6, retired_reason="pruned")
    ).model_dump()
    assert (out["retired_frame"], out["retired_reason"]) == (6, "pruned")


def test_object_public_carries_the_description_flat() -> None:
    about = ObjectDescription(
        "m:O3", ("mug", "cup"), (0.5, 0.25), "scannet200", "object", (0.2, 0.1, 0.3), 0.7, 1.0
    )
    out = views.object_public(dataclasses.replace(SUMMARY, about=about)).model_dump()
    assert (out["label"], out["label_score"], out["kind"], out["height"], out["top"]) == (
        "mug",
        0.5,
        "object",
        0.3,
        1.0,
    )
    assert out["labels"] == [{"label": "mug", "score": 0.5}, {"label": "cup", "score": 0.25}]
    assert out["size"] == [0.2, 0.1, 0.3] and out["vocabulary"] == "scannet200"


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
