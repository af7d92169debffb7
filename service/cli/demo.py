"""``ssg demo``: the main job on the embedded default, end to end.

Generates a sequence (or reuses it), maps it into the local Neo4j with the offline preset, scores the map
against the generated ground truth, starts the API and prints a few example queries with their answers.
Running it again resumes: frames already committed are skipped, so the second run is quick.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

API_START_S = 180.0
"""How long the demo waits for its API to answer /ready (loading PyTorch and MiniLM on a busy 2-core machine
can take over a minute)."""


def demo(
    seed: Annotated[int, typer.Option(help="Scene seed of the generated sequence.")] = 7,
    frames: Annotated[int, typer.Option(help="Frames in the generated sequence.")] = 40,
    width: Annotated[int, typer.Option(help="Image width.")] = 640,
    height: Annotated[int, typer.Option(help="Image height.")] = 480,
    noise: Annotated[int, typer.Option(help="Sensor noise level 0-3.")] = 1,
    map_id: Annotated[str, typer.Option("--map-id", help="Map to write.")] = "demo",
    preset: Annotated[
        str, typer.Option(help="Perception preset: offline, mobilesam, oracle or paper.")
    ] = "offline",
    port: Annotated[int, typer.Option(help="Port of the API started at the end.")] = 8000,
    serve: Annotated[
        bool, typer.Option("--serve/--no-serve", help="Keep the API running after the examples.")
    ] = False,
    fresh: Annotated[bool, typer.Option(help="Delete the map first and map the sequence again.")] = False,
) -> None:
    """Generate a sequence, map it into Neo4j, evaluate it, and query it through the API."""
    from service.config import get_settings
    from service.mapping.config import preset_mapping
    from service.runtime import Runtime
    from service.sources import sim
    from service.worker import Worker, WorkerOptions, build_pipeline, open_frames

    settings = get_settings()
    seq = settings.home / "demo" / f"seed{seed}-f{frames}-{width}x{height}-n{noise}"
    if not (seq / "meta.json").exists():
        typer.echo(f"[1/4] generating {frames} frames of scene {seed} into {seq}")
        t0 = time.monotonic()
        sim.generate(seq, seed=seed, frames=frames, width=width, height=height, noise=noise)
        typer.echo(f"      done in {time.monotonic() - t0:.1f} s")
    else:
        typer.echo(f"[1/4] reusing the generated sequence {seq}")

    with Runtime.open(settings) as runtime:
        store = runtime.store()
        if fresh:
            store.delete_map(map_id)
        typer.echo(
            f"[2/4] mapping it into map {map_id!r} with the {preset} preset (one transaction per frame)"
        )
        worker = Worker(
            store, map_id, build_pipeline(preset), preset_mapping(preset), WorkerOptions(progress=True)
        )
        report = worker.run(open_frames(f"sim:{seq}"))
        typer.echo("      " + report.summary())
        typer.echo("[3/4] scoring the map against the ground truth")
        from service.cli.eval import print_report, run_eval

        print_report(run_eval(runtime, map_id, seq))

    typer.echo(f"[4/4] starting the API on http://127.0.0.1:{port} and asking it a few questions")
    api = _start_api(port)
    try:
        _examples(f"http://127.0.0.1:{port}", map_id, _gt_namer(seq))
        if serve:
            typer.echo(f"\nOperator console: http://127.0.0.1:{port}/console?map={map_id}")
            typer.echo(f"The API keeps running on http://127.0.0.1:{port} (docs at /docs); Ctrl-C stops it.")
            api.wait()
        else:
            typer.echo(
                "\nTo keep querying: `ssg api` (then curl as above, or open the operator console at "
                f"http://127.0.0.1:{port}/console?map={map_id}), or `./ssg.sh demo --serve`."
            )
    finally:
        if api.poll() is None:
            api.terminate()
            try:
                api.wait(timeout=15)
            except subprocess.TimeoutExpired:
                api.kill()


def _start_api(port: int) -> subprocess.Popen[bytes]:
    import httpx

    env = dict(os.environ)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "api", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + API_START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            raise SystemExit(f"the API exited while starting:\n{err[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/ready", timeout=1.0).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    proc.terminate()
    raise SystemExit(f"the API did not become ready on port {port} within {API_START_S:.0f} s")


def _show(title: str, curl: str, lines: list[str]) -> None:
    typer.echo(f"\n# {title}\n$ {curl}")
    for line in lines:
        typer.echo(f"  {line}")


def _fmt_vec(v: Any) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in v) + ")" if v else "?"


def _gt_namer(seq: Path) -> Callable[[Any], str]:
    """Names the ground-truth object nearest to a map position (the demo knows the truth; a robot would not)."""
    import numpy as np

    from service.sources.sim import load_ground_truth

    objs = [o for o in load_ground_truth(seq).objects if len(o.points)]

    def name(centroid: Any) -> str:
        if not centroid or not objs:
            return "?"
        c = np.asarray(centroid, np.float32)
        dist = [float(np.min(np.linalg.norm(o.points - c, axis=1))) for o in objs]
        i = int(np.argmin(dist))
        return f"{objs[i].class_name} ({dist[i] * 100:.0f} cm)"

    return name


def _examples(base: str, map_id: str, gt_name: Callable[[Any], str]) -> None:
    import httpx

    post = "-H 'content-type: application/json' -d"
    with httpx.Client(base_url=base, timeout=30) as http:
        for text in ("a teddy bear", "a mug", "a table"):
            body = {"text": text, "top_k": 3}
            r = http.post(f"/maps/{map_id}/query/text", json=body)
            r.raise_for_status()
            hits = r.json()["hits"]
            _show(
                f"open-vocabulary text query: {text!r}",
                f"curl -s -X POST {base}/maps/{map_id}/query/text {post} '{json.dumps(body)}'",
                [
                    f"{h['object']['id']:<16} cosine {h['score']:.3f}  centroid {_fmt_vec(h['object'].get('centroid'))} m"
                    f"  ground truth nearby: {gt_name(h['object'].get('centroid'))}"
                    for h in hits
                ],
            )
        best = hits[0]["object"]["id"] if hits else None
        query = {
            "query": "MATCH (a:Object {map_id: $map})-[r:STANDING_ON]->(b:Object) "
            "WHERE r.retired_frame IS NULL AND a.retired_frame IS NULL "
            "RETURN a.id AS object, b.id AS support, round(r.score, 2) AS score ORDER BY score DESC LIMIT 5",
            "params": {"map": map_id},
        }
        r = http.post("/cypher", json=query)
        r.raise_for_status()
        res = r.json()
        _show(
            "read-only Cypher, as an LLM agent sends it: what stands on what",
            f"curl -s -X POST {base}/cypher {post} '{json.dumps(query)}'",
            [" | ".join(res["columns"])] + [" | ".join(str(c) for c in row) for row in res["rows"]],
        )
        last = int(http.get(f"/maps/{map_id}").json().get("last_frame") or 0)
        n = last // 2
        r = http.get(f"/maps/{map_id}/frames/{n}/changes")
        r.raise_for_status()
        ch = r.json()
        _show(
            f"history: what frame {n} changed",
            f"curl -s {base}/maps/{map_id}/frames/{n}/changes",
            [
                f"created {len(ch['created'])} objects, updated {len(ch['updated'])}, merged {len(ch['merged'])}, "
                f"predicates added {len(ch.get('predicates_added', []))}, retired {len(ch.get('predicates_retired', []))}"
            ],
        )
        if best:
            r = http.get(f"/objects/{best}/lineage")
            r.raise_for_status()
            lin = r.json()
            obs = lin.get("observations", [])
            frames = sorted({o["frame_idx"] for o in obs})
            _show(
                "lineage of the last best match",
                f"curl -s {base}/objects/{best}/lineage",
                [
                    f"{len(obs)} observations in frames {frames[:12]}{' ...' if len(frames) > 12 else ''}",
                    f"absorbed: {[a['absorbed'] for a in lin.get('absorbed', [])][:6]}  merged into: {(lin.get('merged_into') or {}).get('into')}",
                ],
            )
