"""The pooling of ``ssg bench predicates``: counts summed over sequences, not recalls averaged."""

from __future__ import annotations

import pytest

from service.bench.predicates import SceneResult, pool


def _scene(
    n_gt: int,
    hits20: int,
    hits50: int,
    per: dict[str, tuple[int, int]],
    ms: list[float],
    edges: list[int],
    cpu_ms: list[float] | None = None,
    hits100: int = 0,
    pair_hits: int = 0,
):
    return SceneResult(
        n_gt=n_gt,
        hits={20: hits20, 50: hits50, 100: hits100},
        per_predicate_hits={p: h for p, (h, _) in per.items()},
        per_predicate_gt={p: n for p, (_, n) in per.items()},
        confusion={"STANDING_ON": {"STANDING_ON": per.get("STANDING_ON", (0, 0))[0]}},
        ms=ms,
        edges=edges,
        f1=1.0,
        cpu_ms=cpu_ms if cpu_ms is not None else [],
        pair_hits=pair_hits,
    )


def test_pool_sums_counts_over_sequences() -> None:
    a = _scene(10, 5, 8, {"STANDING_ON": (6, 8), "CLOSE_BY": (2, 2)}, [1.0, 3.0], [10, 30], [0.5, 1.5])
    b = _scene(30, 10, 15, {"STANDING_ON": (9, 10), "INSIDE": (6, 20)}, [2.0], [0])
    f = pool([a, b])
    assert f["n_gt"] == 40 and f["sequences"] == 2
    assert f["R@20"] == pytest.approx(15 / 40) and f["R@50"] == pytest.approx(23 / 40)
    assert f["per_predicate_R@50"] == pytest.approx({"CLOSE_BY": 1.0, "INSIDE": 0.3, "STANDING_ON": 15 / 18})
    assert f["mR@50"] == pytest.approx((1.0 + 0.3 + 15 / 18) / 3)
    assert f["confusion"] == {"STANDING_ON": {"STANDING_ON": 15}}
    assert f["frames_timed"] == 3 and f["ms_per_frame_p50"] == 2.0
    # Frames without edges do not enter the per-50-edges figure: 1 ms / 10 edges and 3 ms / 30 edges -> 5 ms.
    assert f["ms_per_50_edges_p50"] == pytest.approx(5.0)
    # CPU time pools the same way; a sequence without CPU timings counts its wall clock.
    assert f["cpu_ms_per_frame_p50"] == 1.5
    assert f["cpu_ms_per_50_edges_p50"] == pytest.approx(2.5)


def test_pool_gives_r100_the_r50_ceiling_and_the_per_pair_recall() -> None:
    # 40 and 80 triplets: top-50 lists can hold at most 40 + 50 of the 120.
    a = _scene(40, 10, 30, {"STANDING_ON": (30, 40)}, [1.0], [10], hits100=35, pair_hits=36)
    b = _scene(80, 20, 45, {"STANDING_ON": (45, 80)}, [1.0], [10], hits100=70, pair_hits=72)
    f = pool([a, b])
    assert f["R@100"] == pytest.approx(105 / 120)
    assert f["R@50_ceiling"] == pytest.approx(90 / 120)
    assert f["pair_R@1"] == pytest.approx(108 / 120)


def test_run_scene_maps_with_the_presets_mapping_defaults_and_the_model_asked_for(monkeypatch) -> None:
    import service.mapping.mapper as mapper_module
    from service.bench.mapping import perceive
    from service.bench.predicates import run_scene
    from service.mapping.config import MappingConfig, RulesPredicateConfig
    from tests.pipeline.test_bench_pipeline import SAMPLE

    seen: list[MappingConfig] = []

    class Recording(mapper_module.Mapper):
        def __init__(self, spec, config, **kw) -> None:
            seen.append(config)
            super().__init__(spec, config, **kw)

    monkeypatch.setattr(mapper_module, "Mapper", Recording)
    graphs, spec, _ = perceive(f"sim:{SAMPLE}", "oracle", frames=2)
    base = MappingConfig.model_validate({"refinement": "none", "predicates": {"type": "gnn"}})
    res = run_scene(graphs, spec, SAMPLE, RulesPredicateConfig(), base)
    assert [(c.refinement, c.predicates.type) for c in seen] == [("none", "rules")]
    assert res.n_gt > 0 and len(res.ms) == 2


def test_the_cli_refuses_a_bad_set_before_any_scene_is_made(tmp_path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    args = ["bench", "predicates", "--seeds", "7", "--noise", "0", "--presets", "oracle", "--models", "rules"]
    args += ["--frames", "2", "--width", "64", "--height", "48", "--cache", str(tmp_path / "c")]
    bad = CliRunner().invoke(app, [*args, "--set", "mapping.stage2.cannot_lnk=false"])
    assert bad.exit_code != 0 and "no key 'cannot_lnk'" in str(bad.exception or bad.output)
    assert not (tmp_path / "c").exists()  # refused before any scene was generated
    bad = CliRunner().invoke(app, [*args, "--set", "stage2.cannot_link=false"])
    assert bad.exit_code != 0 and "starts with 'mapping.'" in str(bad.exception or bad.output)
