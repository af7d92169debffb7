"""Response models of the console's reads: the 3D scene, the frame timeline, the live status, similarities."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from service.api.models import Vec3


class OrientedBox(BaseModel):
    """A gravity-aligned box: rotated about z by ``yaw``, ``size`` = [l, w, h] along its own axes."""

    center: Vec3
    size: Vec3 = Field(description="metres: l (along yaw), w (across), h (vertical)")
    yaw: float = Field(description="radians about the world z axis")


class SceneObject(BaseModel):
    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    centroid: Vec3
    bbox_min: Vec3
    bbox_max: Vec3
    obb: OrientedBox = Field(description="the oriented box of the points drawn")
    n_voxels: int = Field(description="voxel cells the object holds")
    n_points: int = Field(description="of them, points in this scene (after downsampling)")
    has_thumbnail: bool = Field(
        default=False, description="GET /objects/{id}/thumbnail.jpg has its best view"
    )


class ScenePredicate(BaseModel):
    subject: str
    predicate: str
    object: str
    score: float | None = None
    source: str | None = None
    first_frame: int | None = None


class ScenePublic(BaseModel):
    """A map (now or as of a frame) ready to draw: objects, their points and boxes, and the live predicates."""

    map_id: str
    as_of: int | None = Field(description="the frame the scene describes; null: now")
    voxel_size: float = Field(description="metres; a point stands for one voxel cell")
    point_budget: int = Field(description="most points a scene carries; larger maps are thinned per object")
    n_voxels: int = Field(description="voxel cells of all objects before thinning")
    objects: list[SceneObject]
    points: str = Field(
        description="base64 of little-endian float32 xyz voxel centres (m), object after object in the order "
        "of objects, n_points each"
    )
    predicates: list[ScenePredicate]


class FramePublic(BaseModel):
    frame_idx: int
    t: float | None = Field(default=None, description="seconds (the source's timestamp)")
    pose: list[float] | None = Field(default=None, description="16 floats, row-major camera-to-world")
    committed_ms: int | None = Field(default=None, description="commit time, epoch ms (server clock)")
    n_segments: int | None = None


class FramesPublic(BaseModel):
    map_id: str
    frames: list[FramePublic]


class StatusPublic(BaseModel):
    """What the console's live panel shows: is a worker writing this map, how fast, up to which frame."""

    map_id: str
    last_frame: int | None
    n_objects: int
    lease_owner: str | None = Field(description="the worker holding the writer lease, while it is live")
    lease_expires_in_s: float | None = Field(description="seconds until the lease lapses unless renewed")
    frames_per_s: float | None = Field(description="commit rate over the last frames (null: under 2 frames)")
    last_commit_age_s: float | None = Field(description="seconds since the last frame was committed")


class SimilarityQuery(BaseModel):
    model_config = ConfigDict(extra="forbid")

    text: str = Field(min_length=1, max_length=1000, examples=["a red mug"])
    as_of: int | None = Field(default=None, ge=0, le=2**62, description="objects alive as of this frame")


class Similarity(BaseModel):
    id: str
    score: float = Field(description="cosine similarity in [-1, 1]")


class SimilarityPublic(BaseModel):
    """Every alive object's similarity to a text, best first (the console's heat map)."""

    map_id: str
    text: str
    encoder: str
    as_of: int | None
    scores: list[Similarity]
