"""``ssg bench store`` runs end to end on a tiny size and leaves no map behind (figures are not asserted)."""

from __future__ import annotations

from service.bench.store import StoreBenchConfig, run_store_bench


def test_bench_runs_and_cleans_up(store, driver, reader) -> None:
    cfg = StoreBenchConfig(
        objects=40,
        checkpoints=(20, 40),
        window=3,
        segments_per_frame=6,
        new_per_frame=4,
        voxels_per_object=30,
        embedding_dim=384,
        dense_dim=8,
        naive_frames=2,
        warmup_frames=2,
    )
    figures = run_store_bench(driver, cfg, progress=False)
    assert [w["objects"] for w in figures["batched"]] == [20, 40]
    assert figures["frames"] == 10
    assert figures["naive"]["frames"] == 2 and figures["naive"]["ratio_p50"] > 0
    assert len(figures["map_ids"]) == 3
    assert not set(figures["map_ids"]) & {m.map_id for m in reader.list_maps()}
