"""The paper's incremental predicate prediction network (Section 4): a heterogeneous GraphSAGE in torch.

Graph (one per frame): *local* nodes are this frame's segments, *global* nodes the objects they were
associated with plus their neighbours through already-predicted predicates.

- Node features: a PointNet embedding of 256 points sampled from the node's voxels (centred on the node's
  centroid), the descriptor [c, std, l, w, h, L, V], and the dense feature (DINOv2 / EfficientNet).
- Edges: local-local (touching segments), global-global (predicted predicates, each carrying the GloVe-50d
  embedding of its label), and the matching edges between a segment and its object. Every edge type has its
  own linear layer; matching edges get one per direction (local->global and global->local), so that the
  global prior reaches the local edges that are classified.
- Layer (x2): ``x_i' = ReLU(W_gamma [x_i, mean_j(W_t x_j + phi(e_ji))])`` with ``phi`` a linear layer on the
  label embedding (global-global edges only; zero elsewhere), messages of all edge types into a node summed.
- Edge head on each directed local edge: an MLP on [n_i, n_j, edge descriptor], multilabel sigmoid (an edge
  may get no label and then adds nothing to the map).

Checkpoints are ``.safetensors`` (no pickle) with the architecture in the metadata; ``save_checkpoint`` and
``GnnPredicateModel.from_config`` are the only ways in and out. The trained checkpoint ships in
``weights/`` (``ssg train predicates``; its README has the command that made it).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor, nn

from service.errors import InvalidInput, ModelUnavailable
from service.mapping.config import GnnPredicateConfig
from service.mapping.predicates.base import PredicateContext
from service.mapping.predicates.glove import GLOVE_DIM, label_embeddings
from service.records import DESCRIPTOR_DIM, PREDICATES, Predicate

FORMAT = "ssg-ipp-gnn"
FORMAT_VERSION = "1"
N_POINTS = 256
EDGE_DESCRIPTOR_DIM = 11


PACKAGED_CHECKPOINT = "ipp_gnn.safetensors"
"""The trained checkpoint shipped in the package (``service/mapping/predicates/weights/``), see its README."""


def default_checkpoint() -> Path:
    """The packaged checkpoint's path (what ``GnnPredicateConfig(checkpoint=None)`` loads)."""
    return Path(__file__).resolve().parent / "weights" / PACKAGED_CHECKPOINT


@dataclass(frozen=True)
class GnnArch:
    """Architecture hyper-parameters, stored in the checkpoint's metadata."""

    dense_dim: int
    hidden: int = 128
    point_dim: int = 64
    layers: int = 2
    predicates: tuple[str, ...] = PREDICATES


def edge_descriptor(di: Float[Tensor, "E 11"], dj: Float[Tensor, "E 11"]) -> Float[Tensor, "E 11"]:
    """The paper's edge descriptor from node descriptors [c, std, l, w, h, L, V] of i and j.

    ``[c_j - c_i, std_j - std_i, log(l_j/l_i), log(w_j/w_i), log(h_j/h_i), log(L_j/L_i), log(V_j/V_i)]``;
    antisymmetric: swapping i and j negates it.

    Shapes:
        di, dj: (E, 11) -> (E, 11).
    """
    eps = 1e-6
    return torch.cat(
        [
            dj[:, 0:3] - di[:, 0:3],
            dj[:, 3:6] - di[:, 3:6],
            torch.log(dj[:, 6:11].clamp_min(eps)) - torch.log(di[:, 6:11].clamp_min(eps)),
        ],
        dim=1,
    )


class PointNet(nn.Module):
    """Shared per-point MLP and max pooling (Qi et al., 2017), without the input transforms.

    Shapes:
        points: (N, P, 3) -> (N, out_dim); invariant to the order of the P points.
    """

    def __init__(self, out_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(3, 32), nn.ReLU(), nn.Linear(32, 64), nn.ReLU(), nn.Linear(64, out_dim)
        )

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(points).max(dim=1).values


class HeteroSageLayer(nn.Module):
    """One heterogeneous GraphSAGE layer over local (l) and global (g) nodes."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.w_ll = nn.Linear(dim, dim)
        self.w_gg = nn.Linear(dim, dim)
        self.w_lg = nn.Linear(dim, dim)
        self.w_gl = nn.Linear(dim, dim)
        self.phi = nn.Linear(GLOVE_DIM, dim)
        self.gamma_l = nn.Linear(2 * dim, dim)
        self.gamma_g = nn.Linear(2 * dim, dim)

    @staticmethod
    def _mean(messages: Tensor, target: Tensor, n: int) -> Tensor:
        out = torch.zeros(n, messages.shape[1], dtype=messages.dtype)
        if target.numel() == 0:
            return out
        out.index_add_(0, target, messages)
        count = torch.zeros(n, dtype=messages.dtype).index_add_(
            0, target, torch.ones_like(target, dtype=messages.dtype)
        )
        return out / count.clamp_min(1.0)[:, None]

    def forward(
        self,
        xl: Tensor,
        xg: Tensor,
        ll: Tensor,
        gg: Tensor,
        gg_label: Tensor,
        lg: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Shapes: xl (Nl, d), xg (Ng, d), ll (2, Ell) src->dst, gg (2, Egg), gg_label (Egg, 50), lg (2, Elg) local->global."""
        nl, ng = xl.shape[0], xg.shape[0]
        agg_l = self._mean(self.w_ll(xl[ll[0]]), ll[1], nl) + self._mean(self.w_gl(xg[lg[1]]), lg[0], nl)
        agg_g = self._mean(self.w_gg(xg[gg[0]]) + self.phi(gg_label), gg[1], ng) + self._mean(
            self.w_lg(xl[lg[0]]), lg[1], ng
        )
        return (
            torch.relu(self.gamma_l(torch.cat([xl, agg_l], dim=1))),
            torch.relu(self.gamma_g(torch.cat([xg, agg_g], dim=1))),
        )


class PredicateGNN(nn.Module):
    """The whole network: node encoder, two heterogeneous GraphSAGE layers, the edge head."""

    def __init__(self, arch: GnnArch) -> None:
        super().__init__()
        self.arch = arch
        self.pointnet = PointNet(arch.point_dim)
        self.encode = nn.Linear(arch.point_dim + DESCRIPTOR_DIM + arch.dense_dim, arch.hidden)
        self.layers = nn.ModuleList(HeteroSageLayer(arch.hidden) for _ in range(arch.layers))
        self.head = nn.Sequential(
            nn.Linear(2 * arch.hidden + EDGE_DESCRIPTOR_DIM, arch.hidden),
            nn.ReLU(),
            nn.Linear(arch.hidden, len(arch.predicates)),
        )

    def node_features(self, points: Tensor, desc: Tensor, dense: Tensor) -> Tensor:
        """Shapes: points (N, 256, 3), desc (N, 11), dense (N, D) -> (N, hidden)."""
        return torch.relu(self.encode(torch.cat([self.pointnet(points), desc, dense], dim=1)))

    def forward(
        self,
        local: tuple[Tensor, Tensor, Tensor],
        glob: tuple[Tensor, Tensor, Tensor],
        ll: Tensor,
        gg: Tensor,
        gg_label: Tensor,
        lg: Tensor,
        edges: Tensor,
    ) -> Tensor:
        """Logits (E, n_predicates) for the directed local edges ``edges`` (2, E) (subject, object).

        ``local`` and ``glob`` are (points, descriptor, dense) per node set.
        """
        xl = self.node_features(*local)
        xg = self.node_features(*glob) if glob[0].shape[0] else torch.zeros(0, self.arch.hidden)
        for layer in self.layers:
            xl, xg = layer(xl, xg, ll, gg, gg_label, lg)
        d = local[1]
        e = edge_descriptor(d[edges[0]], d[edges[1]])
        return self.head(torch.cat([xl[edges[0]], xl[edges[1]], e], dim=1))


def save_checkpoint(model: PredicateGNN, path: Path, extra: dict[str, object] | None = None) -> None:
    """Write weights and architecture as one ``.safetensors`` file; ``extra`` (training config, validation
    metrics) is stored as JSON strings in the metadata beside them (``checkpoint_metadata`` reads it)."""
    from safetensors.torch import save_file

    arch = asdict(model.arch)
    arch["predicates"] = list(model.arch.predicates)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "arch": json.dumps(arch)}
    for k, v in (extra or {}).items():
        meta[k] = json.dumps(v, sort_keys=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata=meta)


def checkpoint_metadata(path: Path) -> dict[str, object]:
    """The JSON metadata of a checkpoint (``arch`` and what ``save_checkpoint``'s ``extra`` held)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    return {k: (json.loads(v) if k not in ("format", "version") else v) for k, v in meta.items()}


def load_checkpoint(path: Path) -> PredicateGNN:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        ModelUnavailable: missing file, another format or version, or weights that do not fit the architecture.
    """
    from safetensors import safe_open
    from safetensors.torch import load_file

    if not path.is_file():
        raise ModelUnavailable(
            f"predicate GNN checkpoint {path} does not exist; train one or use predicates.type = 'rules'"
        )
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise ModelUnavailable(
            f"predicate GNN checkpoint {path} is not a readable .safetensors file: {exc}"
        ) from exc
    if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
        raise ModelUnavailable(
            f"{path} is not a {FORMAT} v{FORMAT_VERSION} checkpoint (format={meta.get('format')!r}, "
            f"version={meta.get('version')!r})"
        )
    raw = json.loads(meta["arch"])
    labels = tuple(raw.pop("predicates"))
    unknown = [p for p in labels if p not in PREDICATES]
    if unknown:
        raise ModelUnavailable(f"{path}: predicate labels {unknown} are not in {PREDICATES}")
    model = PredicateGNN(GnnArch(predicates=labels, **raw))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ModelUnavailable(f"{path}: weights do not fit the stored architecture: {exc}") from exc
    model.eval()
    return model


def sample_points(
    voxels: np.ndarray,
    centroid: np.ndarray,
    voxel_size: float,
    key: str,
    seed: int,
    *,
    centres: bool = False,
    ordered: bool = False,
) -> np.ndarray:
    """256 voxel centres (with repetition when fewer), centred on ``centroid``, chosen by a seed and ``key``.

    With ``centres`` the rows of ``voxels`` are already points (metres), taken as they are; ``ordered``: the
    rows are known to be distinct and in lexicographic (x, y, z) order already, the order the sample is drawn
    in (not sorted again: the same sample).

    Shapes:
        voxels: (M, 3) -> (256, 3) float32.
    """
    v = np.asarray(voxels, dtype=np.float64).reshape(-1, 3)
    if v.shape[0] == 0:
        return np.zeros((N_POINTS, 3), dtype=np.float32)
    # Sort first: the stored order of a voxel set carries no meaning, the sample must not depend on it.
    if not ordered:
        v = v[np.lexsort((v[:, 2], v[:, 1], v[:, 0]))]
    rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
    idx = rng.choice(v.shape[0], size=N_POINTS, replace=v.shape[0] < N_POINTS)
    pts = v[idx] if centres else (v[idx] + 0.5) * voxel_size
    return (pts - np.asarray(centroid, dtype=np.float64)).astype(np.float32)


def node_descriptor(points_up: np.ndarray, voxel_size: float) -> np.ndarray:
    """The paper's descriptor [c, std, l, w, h, L, V] of voxel centres already in the up frame.

    ``c`` is the box centre, ``std`` the per-axis standard deviation, ``l, w, h`` the box sides along the up
    frame's axes (``h`` along up), ``L`` the longest side and ``V`` the box volume; sides add one voxel (the
    centres' extent plus half a voxel each side). Computed here rather than taken from the pipeline so that
    local segments and global objects are described alike, relative to the up axis.

    Shapes:
        points_up: (M, 3) -> (11,) float32.
    """
    p = np.asarray(points_up, np.float64).reshape(-1, 3)
    if not len(p):
        return np.zeros(DESCRIPTOR_DIM, np.float32)
    lo, hi, std = _column_stats(p)
    sides = hi - lo + voxel_size
    c = (lo + hi) / 2
    return np.concatenate([c, std, sides, [sides.max()], [float(np.prod(sides))]]).astype(np.float32)


def _column_stats(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``p.min(axis=0)``, ``p.max(axis=0)`` and ``p.std(axis=0)`` of (M, 3) rows, bit for bit, on the columns
    as contiguous rows (numpy's axis-0 reductions of narrow rows are several times slower). numpy sums along
    axis 0 row after row, so the sums are running sums, as ``cumsum`` adds."""
    t = np.ascontiguousarray(p.T)
    n = p.shape[0]
    mean = np.cumsum(t, axis=1)[:, -1] / n
    x = t - mean[:, None]
    x *= x
    return t.min(axis=1), t.max(axis=1), np.sqrt(np.cumsum(x, axis=1)[:, -1] / n)


@dataclass(frozen=True, eq=False)
class FrameGraph:
    """The network's input for one frame (or a batch of frames, :func:`collate`), and the directed edges.

    ``local`` / ``glob``: (points (N, 256, 3), descriptor (N, 11), dense (N, D)); ``ll`` (2, Ell) local edges
    in both directions; ``gg`` (2, Egg) live predicates with ``gg_label`` (Egg, 50) their label vectors;
    ``lg`` (2, Elg) segment -> its object; ``edges`` (2, E) the directed local edges to classify, each
    unordered pair once per direction; ``labels`` (E, C) the multi-hot targets when training (else None).
    """

    local: tuple[Tensor, Tensor, Tensor]
    glob: tuple[Tensor, Tensor, Tensor]
    ll: Tensor
    gg: Tensor
    gg_label: Tensor
    lg: Tensor
    edges: Tensor
    labels: Tensor | None = None

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[1])


def collate(frames: list[FrameGraph]) -> FrameGraph:
    """Several frames as one disjoint graph: node indices of each frame offset by the nodes before it.

    Messages never cross frames (no edge joins two frames' nodes), so the batch computes what each frame
    alone computes.
    """
    if not frames:
        raise InvalidInput("collate needs at least one frame")
    nl = np.cumsum([0] + [f.local[0].shape[0] for f in frames])
    ng = np.cumsum([0] + [f.glob[0].shape[0] for f in frames])

    def off(t: Tensor, a: int, b: int) -> Tensor:
        return t + torch.tensor([[a], [b]], dtype=torch.long)

    labels = [f.labels for f in frames]
    return FrameGraph(
        local=tuple(torch.cat([f.local[k] for f in frames]) for k in range(3)),  # type: ignore[arg-type]
        glob=tuple(torch.cat([f.glob[k] for f in frames]) for k in range(3)),  # type: ignore[arg-type]
        ll=torch.cat([off(f.ll, int(nl[i]), int(nl[i])) for i, f in enumerate(frames)], dim=1),
        gg=torch.cat([off(f.gg, int(ng[i]), int(ng[i])) for i, f in enumerate(frames)], dim=1),
        gg_label=torch.cat([f.gg_label for f in frames]),
        lg=torch.cat([off(f.lg, int(nl[i]), int(ng[i])) for i, f in enumerate(frames)], dim=1),
        edges=torch.cat([off(f.edges, int(nl[i]), int(nl[i])) for i, f in enumerate(frames)], dim=1),
        labels=None if any(x is None for x in labels) else torch.cat(labels),  # type: ignore[arg-type]
    )


def _lexicographic(rows: np.ndarray) -> bool:
    """Whether the (M, 3) rows are distinct and in increasing (x, y, z) lexicographic order."""
    if len(rows) < 2:
        return True
    d = rows[1:] - rows[:-1]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    return bool(((dx > 0) | ((dx == 0) & ((dy > 0) | ((dy == 0) & (dz > 0))))).all())


def _node_inputs(
    voxel_sets: list[np.ndarray],
    keys: list[str],
    dense: list[np.ndarray],
    vs: float,
    rot: np.ndarray | None,
    up: object,
    seed: int,
    dense_dim: int,
    cache: dict[tuple, tuple[np.ndarray, np.ndarray]] | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Per node: sampled points and descriptor of its voxels in the up frame (``rot``), and its dense feature.

    ``cache`` holds (sample, descriptor) keyed by ``keys[i]`` and the voxels' content (``encode_frame``).
    """
    pts, desc = [], []
    for v, key in zip(voxel_sets, keys, strict=True):
        arr = np.ascontiguousarray(np.asarray(v).reshape(-1, 3))
        ck = (key, arr.shape[0], arr.dtype.str, zlib.crc32(arr.tobytes()), up, vs, seed)
        hit = cache.get(ck) if cache is not None else None
        if hit is None:
            c = (arr.astype(np.float64) + 0.5) * vs
            if rot is not None:
                c = c @ rot.T
            d = node_descriptor(c, vs)
            # Cells in (x, y, z) order (an object's sorted keys) keep that order through the map to
            # centres when the world frame is the up frame.
            ordered = rot is None and _lexicographic(arr)
            hit = (sample_points(c, d[0:3], 1.0, key, seed, centres=True, ordered=ordered), d)
            if cache is not None:
                if len(cache) > 20000:
                    cache.clear()
                cache[ck] = hit
        pts.append(hit[0])
        desc.append(hit[1])
    n = len(voxel_sets)
    return (
        torch.from_numpy(np.stack(pts) if n else np.zeros((0, N_POINTS, 3), np.float32)),
        torch.from_numpy(np.stack(desc) if n else np.zeros((0, DESCRIPTOR_DIM), np.float32)),
        torch.from_numpy(np.stack(dense).astype(np.float32) if n else np.zeros((0, dense_dim), np.float32)),
    )


def encode_frame(
    ctx: PredicateContext,
    dense_dim: int,
    label_vectors: dict[str, Tensor],
    seed: int = 0,
    cache: dict[tuple, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[FrameGraph, list[tuple[int, int]]] | None:
    """The network's input for one frame's context, and the (subject, object) segment index of each edge.

    Local edges are this frame's candidate segment pairs whose objects form a pair of ``ctx``; each is
    classified in both directions. Points and descriptors are taken in the up frame (``ctx.up``), so a
    rotated world gives the same input. ``None`` when the frame has no such edge.

    ``cache``: per node, (sample, descriptor) keyed by the node's sampling key and its voxels' content (a
    CRC of the bytes and the count), so an object unchanged since the last frame is not sampled again; a
    content key makes the result the same with or without the cache.
    """
    from service.mapping.predicates.rules import up_rotation

    segs = ctx.local.segments
    if not segs or not ctx.pairs:
        return None
    wanted = {frozenset(p) for p in ctx.pairs}
    edges = [
        (i, j)
        for i, j in np.asarray(ctx.local.touching, dtype=np.int64).reshape(-1, 2).tolist()
        if ctx.segment_objects[i] != ctx.segment_objects[j]
        and frozenset((ctx.segment_objects[i], ctx.segment_objects[j])) in wanted
    ]
    if not edges:
        return None
    if int(segs[0].dense.shape[0]) != dense_dim:
        raise InvalidInput(
            f"the predicate GNN was built for {dense_dim}-d dense features, the map has {segs[0].dense.shape[0]}-d"
        )
    vs = ctx.voxel_size
    rot = up_rotation(ctx.up)

    def nodes(
        voxel_sets: list[np.ndarray], keys: list[str], dense: list[np.ndarray]
    ) -> tuple[Tensor, Tensor, Tensor]:
        return _node_inputs(voxel_sets, keys, dense, vs, rot, ctx.up, seed, dense_dim, cache)

    # Local samples are keyed by the segment's content, not its index, so segment order cannot matter.
    local = nodes(
        [s.voxels for s in segs],
        [np.asarray(s.centroid, np.float32).tobytes().hex() for s in segs],
        [s.dense for s in segs],
    )
    objs = ctx.objects
    gidx = {o.id: k for k, o in enumerate(objs)}
    glob = nodes([o.voxels for o in objs], [o.id for o in objs], [o.dense for o in objs])
    ll = torch.tensor(
        [[i for i, j in edges] + [j for i, j in edges], [j for i, j in edges] + [i for i, j in edges]],
        dtype=torch.long,
    )
    live = [p for p in ctx.live if p.subject in gidx and p.object in gidx]
    gg = torch.tensor(
        [[gidx[p.subject] for p in live], [gidx[p.object] for p in live]], dtype=torch.long
    ).reshape(2, -1)
    gg_label = torch.stack([label_vectors[p.predicate] for p in live]) if live else torch.zeros(0, GLOVE_DIM)
    match = [(j, gidx[oid]) for j, oid in enumerate(ctx.segment_objects) if oid in gidx]
    lg = torch.tensor([[a for a, _ in match], [b for _, b in match]], dtype=torch.long).reshape(2, -1)
    directed = edges + [(j, i) for i, j in edges]
    e = torch.tensor([[i for i, _ in directed], [j for _, j in directed]], dtype=torch.long)
    return FrameGraph(local, glob, ll, gg, gg_label, lg, e), directed


def forward_frame(model: PredicateGNN, g: FrameGraph) -> Tensor:
    """Logits (E, C) of the directed edges of ``g``."""
    return model(g.local, g.glob, g.ll, g.gg, g.gg_label, g.lg, g.edges)


class GnnPredicateModel:
    """``PredicateModel`` wrapping a trained ``PredicateGNN``.

    Decision rule (contradictions): the network scores every label in both directions of a pair; the pair
    gets the single (direction, label) of highest probability when it reaches ``threshold``, else nothing
    (the multi-label head lets an edge carry no label). One predicate per pair, as the rules and the
    generated ground truth: A on B excludes B on A, STANDING_ON excludes LYING_ON. A pair seen through
    several segment pairs in one frame keeps its best.
    """

    source = "gnn"

    def __init__(self, model: PredicateGNN, config: GnnPredicateConfig, label_vectors: np.ndarray) -> None:
        self.model = model
        self.config = config
        self._labels = model.arch.predicates
        # GloVe vectors of the labels the global layer can carry (all known predicates).
        self._label_vec = {p: torch.from_numpy(label_vectors[i]) for i, p in enumerate(PREDICATES)}
        self._nodes: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_config(cls, config: GnnPredicateConfig) -> GnnPredicateModel:
        """Load the checkpoint and the GloVe label vectors named by the config (offline)."""
        model = load_checkpoint(config.checkpoint or default_checkpoint()).to(config.device)
        return cls(model, config, label_embeddings(PREDICATES, config.glove_dir))

    @torch.no_grad()
    def predict(self, ctx: PredicateContext) -> tuple[Predicate, ...]:
        """At most one predicate per pair of ``ctx`` (class docstring)."""
        enc = encode_frame(ctx, self.model.arch.dense_dim, self._label_vec, self.config.seed, self._nodes)
        if enc is None:
            return ()
        g, directed = enc
        with intra_op_threads(self.config.threads if self.config.device == "cpu" else None):
            probs = torch.sigmoid(forward_frame(self.model, g)).numpy()
        best: dict[frozenset[str], tuple[float, str, str, str]] = {}
        for k, (i, j) in enumerate(directed):
            s, o = ctx.segment_objects[i], ctx.segment_objects[j]
            c = int(np.argmax(probs[k]))
            p = round(float(probs[k, c]), 6)
            if p < self.config.threshold:
                continue
            label = self._labels[c]
            if label in SYMMETRIC_PREDICATES and _seq_key(o) < _seq_key(s):
                s, o = o, s
            cand = (p, label, s, o)
            key = frozenset((s, o))
            cur = best.get(key)
            if cur is None or (cand[0], cand[1], cand[2]) > (cur[0], cur[1], cur[2]):
                best[key] = cand
        return tuple(
            sorted(
                (Predicate(s, label, o, p, self.source) for p, label, s, o in best.values()),
                key=lambda x: (x.subject, x.predicate, x.object),
            )
        )


SYMMETRIC_PREDICATES = frozenset({"TOUCHING", "CLOSE_BY"})


@contextmanager
def intra_op_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` for the calling thread (torch keeps the setting per thread),
    restored on exit; ``None``: unchanged."""
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _seq_key(oid: str) -> tuple[int, str]:
    head, _, tail = oid.rpartition(":O")
    return (int(tail), head) if tail.isdigit() else (-1, oid)
