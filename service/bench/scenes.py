"""Generated sequences perceived once and cached: the local graphs of a (seed, noise, preset) on disk.

``ssg bench predicates`` and ``ssg train predicates`` both need the same thing: a generated scene
(``service.sources.sim.generate``) run through a perception preset. Perception dominates their cost (15-50 s
per 40-frame sequence at 320x240 on 2 cores), so the local graphs are written once per frame with
``service.pipeline.graph_io`` under ``CACHE/<seed>-n<noise>-f<frames>-<w>x<h>/<preset>/`` and reused; the
sequence itself lies beside them in ``.../seq``. Everything is deterministic per seed, so a cache is only a
shortcut: deleting it gives the same graphs again.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from service.records import LocalGraph, MapSpec


@dataclass(frozen=True)
class SceneKey:
    """What identifies a generated, perceived sequence."""

    seed: int
    noise: int
    frames: int = 40
    width: int = 320
    height: int = 240

    @property
    def name(self) -> str:
        return f"{self.seed}-n{self.noise}-f{self.frames}-{self.width}x{self.height}"


def sequence_dir(key: SceneKey, cache: Path) -> Path:
    """The generated sequence of ``key`` (generated on first use, and again after an interrupted generation:
    ``meta.json`` is the generator's last file)."""
    from service.sources.sim import generate

    seq = cache / key.name / "seq"
    if not (seq / "meta.json").is_file():
        generate(seq, seed=key.seed, frames=key.frames, width=key.width, height=key.height, noise=key.noise)
    return seq


def perceived(key: SceneKey, preset: str, cache: Path) -> tuple[list[LocalGraph], MapSpec, Path]:
    """The local graphs of the sequence of ``key`` through ``preset``, its map spec and its directory."""
    from service.pipeline.graph_io import load_local_graph, save_local_graph

    seq = sequence_dir(key, cache)
    out = cache / key.name / preset
    done = out / "spec.json"
    if not done.is_file():
        from service.bench.mapping import perceive

        graphs, spec, _fps = perceive(f"sim:{seq}", preset)
        for g in graphs:
            save_local_graph(
                out / f"{g.frame_idx:06d}.npz", g, voxel_size=spec.voxel_size, encoder=spec.encoder
            )
        done.write_text(
            json.dumps(
                {
                    "encoder": spec.encoder,
                    "semantic_dim": spec.semantic_dim,
                    "dense_dim": spec.dense_dim,
                    "voxel_size": spec.voxel_size,
                }
            )
        )
    meta = json.loads(done.read_text())
    spec = MapSpec(
        f"{key.name}-{preset}", meta["encoder"], meta["semantic_dim"], meta["dense_dim"], meta["voxel_size"]
    )
    graphs = [load_local_graph(p)[0] for p in sorted(out.glob("*.npz"))]
    return graphs, spec, seq
