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
``GnnPredicateModel.from_config`` are the only ways in and out. No trained weights ship with the project.
"""

from __future__ import annotations

import json
import zlib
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


def save_checkpoint(model: PredicateGNN, path: Path) -> None:
    """Write weights and architecture as one ``.safetensors`` file."""
    from safetensors.torch import save_file

    arch = asdict(model.arch)
    arch["predicates"] = list(model.arch.predicates)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "arch": json.dumps(arch)}
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata=meta)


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
    voxels: np.ndarray, centroid: np.ndarray, voxel_size: float, key: str, seed: int
) -> np.ndarray:
    """256 voxel centres (with repetition when fewer), centred on ``centroid``, chosen by a seed and ``key``.

    Shapes:
        voxels: (M, 3) -> (256, 3) float32.
    """
    v = np.asarray(voxels, dtype=np.float64).reshape(-1, 3)
    if v.shape[0] == 0:
        return np.zeros((N_POINTS, 3), dtype=np.float32)
    # Sort first: the stored order of a voxel set carries no meaning, the sample must not depend on it.
    v = v[np.lexsort((v[:, 2], v[:, 1], v[:, 0]))]
    rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
    idx = rng.choice(v.shape[0], size=N_POINTS, replace=v.shape[0] < N_POINTS)
    return ((v[idx] + 0.5) * voxel_size - np.asarray(centroid, dtype=np.float64)).astype(np.float32)


class GnnPredicateModel:
    """``PredicateModel`` wrapping a trained ``PredicateGNN``."""

    source = "gnn"

    def __init__(self, model: PredicateGNN, config: GnnPredicateConfig, label_vectors: np.ndarray) -> None:
        self.model = model
        self.config = config
        self._labels = model.arch.predicates
        # GloVe vectors of the labels the global layer can carry (all known predicates).
        self._label_vec = {p: torch.from_numpy(label_vectors[i]) for i, p in enumerate(PREDICATES)}

    @classmethod
    def from_config(cls, config: GnnPredicateConfig) -> GnnPredicateModel:
        """Load the checkpoint and the GloVe label vectors named by the config (offline)."""
        model = load_checkpoint(config.checkpoint).to(config.device)
        return cls(model, config, label_embeddings(PREDICATES, config.glove_dir))

    def _check_dims(self, dense_dim: int) -> None:
        if dense_dim != self.model.arch.dense_dim:
            raise InvalidInput(
                f"the predicate GNN was built for {self.model.arch.dense_dim}-d dense features, the map has {dense_dim}-d"
            )

    @torch.no_grad()
    def predict(self, ctx: PredicateContext) -> tuple[Predicate, ...]:
        """Label probabilities on every directed touching local edge whose objects form a pair of ``ctx``."""
        segs = ctx.local.segments
        if not segs or not ctx.pairs:
            return ()
        self._check_dims(int(segs[0].dense.shape[0]))
        seed, vs = self.config.seed, ctx.voxel_size
        wanted = {frozenset(p) for p in ctx.pairs}
        edges = [
            (i, j)
            for i, j in np.asarray(ctx.local.touching, dtype=np.int64).reshape(-1, 2).tolist()
            if frozenset((ctx.segment_objects[i], ctx.segment_objects[j])) in wanted
        ]
        if not edges:
            return ()
        # Local samples are keyed by the segment's content, not its index, so segment order cannot matter.
        lp = np.stack(
            [
                sample_points(
                    s.voxels, s.centroid, vs, np.asarray(s.centroid, np.float32).tobytes().hex(), seed
                )
                for s in segs
            ]
        )
        local = (
            torch.from_numpy(lp),
            torch.from_numpy(np.stack([s.descriptor for s in segs]).astype(np.float32)),
            torch.from_numpy(np.stack([s.dense for s in segs]).astype(np.float32)),
        )
        objs = ctx.objects
        gidx = {o.id: k for k, o in enumerate(objs)}
        gp = (
            np.stack([sample_points(o.voxels, o.centroid, vs, o.id, seed) for o in objs])
            if objs
            else np.zeros((0, N_POINTS, 3), dtype=np.float32)
        )
        glob = (
            torch.from_numpy(gp),
            torch.from_numpy(
                np.stack([o.descriptor for o in objs]).astype(np.float32)
                if objs
                else np.zeros((0, 11), np.float32)
            ),
            torch.from_numpy(
                np.stack([o.dense for o in objs]).astype(np.float32)
                if objs
                else np.zeros((0, self.model.arch.dense_dim), np.float32)
            ),
        )
        ll = torch.tensor(
            [[i for i, j in edges] + [j for i, j in edges], [j for i, j in edges] + [i for i, j in edges]],
            dtype=torch.long,
        )
        live = [p for p in ctx.live if p.subject in gidx and p.object in gidx]
        gg = torch.tensor(
            [[gidx[p.subject] for p in live], [gidx[p.object] for p in live]], dtype=torch.long
        ).reshape(2, -1)
        gg_label = (
            torch.stack([self._label_vec[p.predicate] for p in live]) if live else torch.zeros(0, GLOVE_DIM)
        )
        match = [(j, gidx[oid]) for j, oid in enumerate(ctx.segment_objects) if oid in gidx]
        lg = torch.tensor([[a for a, _ in match], [b for _, b in match]], dtype=torch.long).reshape(2, -1)
        directed = edges + [(j, i) for i, j in edges]
        e = torch.tensor([[i for i, _ in directed], [j for _, j in directed]], dtype=torch.long)
        probs = torch.sigmoid(self.model(local, glob, ll, gg, gg_label, lg, e)).numpy()
        best: dict[tuple[str, str, str], float] = {}
        for k, (i, j) in enumerate(directed):
            s, o = ctx.segment_objects[i], ctx.segment_objects[j]
            for c, label in enumerate(self._labels):
                p = float(probs[k, c])
                if p >= self.config.threshold:
                    key = (s, label, o)
                    best[key] = max(best.get(key, 0.0), round(p, 6))
        return tuple(
            Predicate(s, label, o, score, self.source) for (s, label, o), score in sorted(best.items())
        )
