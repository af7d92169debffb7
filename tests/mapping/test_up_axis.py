"""The map's up axis: resolved from the configuration or the source, stored in the frame that sets or changes it,
and continued by a resumed mapper."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import MappingConfig
from service.mapping.mapper import Mapper
from service.mapping.up_axis import UP_REFRESH_FRAMES, Z_UP, UpTracker, describe_up, resolve_up
from service.records import MapSpec, MapUp

VS = 0.05
D, E = 32, 16
T0 = np.eye(4)


def _spec() -> MapSpec:
    return MapSpec("m", "test", E, D, VS)


def test_the_source_decides_where_the_config_does_not() -> None:
    sim = SimpleNamespace(name="sim:/x", up=(0.0, -2.0, 0.0))
    assert resolve_up(None, sim) == (0.0, -1.0, 0.0)
    assert resolve_up(None, SimpleNamespace(name="tum:/data/fr1_desk")) == "auto"
    assert resolve_up(None, SimpleNamespace(name="scannet:/s")) == Z_UP
    assert resolve_up(None, None) == Z_UP
    assert resolve_up("auto", sim) == "auto"
    assert resolve_up((0.0, 0.0, 3.0), sim) == (0.0, 0.0, 1.0)
    assert "format's default" in describe_up("auto", SimpleNamespace(name="tum:/d"))
    assert "source says so" in describe_up((0.0, -1.0, 0.0), sim)


def test_a_given_axis_is_stored_once_by_the_first_frame() -> None:
    t = UpTracker((0.0, -1.0, 0.0))
    assert t.at(3, T0, lambda: []) == (0.0, -1.0, 0.0)
    assert t.take(3) == MapUp((0.0, -1.0, 0.0), "given", 3)
    assert t.take(4) is None
    # Resumed with the same axis: nothing to write; a default config (None: +z) on a map made with +z neither.
    assert UpTracker((0.0, -1.0, 0.0), t.stored).take(5) is None
    assert UpTracker(None, MapUp(Z_UP, "given", 0)).take(5) is None


def test_a_changed_given_axis_replaces_the_stored_one_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="service.mapping.up_axis"):
        t = UpTracker((0.0, 0.0, 1.0), MapUp((0.0, -1.0, 0.0), "estimated", 20))
    assert "replaced by the configured" in caplog.text
    assert t.take(31) == MapUp(Z_UP, "given", 31)


def test_auto_keeps_a_stored_given_axis_and_continues_a_stored_estimate() -> None:
    kept = UpTracker("auto", MapUp((0.0, -1.0, 0.0), "given", 0))
    assert kept.at(50, T0, lambda: pytest.fail("a given axis is not estimated")) == (0.0, -1.0, 0.0)
    assert kept.take(50) is None
    est = MapUp((0.0, 0.0, 1.0), "estimated", 20)
    t = UpTracker("auto", est)
    # Before the next scheduled estimate the stored one is used as it is.
    assert t.at(20 + UP_REFRESH_FRAMES - 1, T0, lambda: pytest.fail("not due yet")) == (0.0, 0.0, 1.0)
    assert t.take(29) is None
    # Due: no plane in the clouds keeps the current axis, and the estimate's frame is stored.
    assert t.at(30, T0, lambda: []) == (0.0, 0.0, 1.0)
    assert t.take(30) == MapUp((0.0, 0.0, 1.0), "estimated", 30)


def test_auto_estimates_a_floor_and_stores_it_as_estimated() -> None:
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 3, 4000), np.zeros(4000), rng.uniform(0, 3, 4000)]  # the plane y = 0
    T = np.eye(4)  # an OpenCV camera at identity: its up is -y
    t = UpTracker("auto")
    assert t.at(0, T, lambda: [floor]) == pytest.approx((0.0, -1.0, 0.0), abs=1e-9)
    assert t.take(0) == MapUp(t.current, "estimated", 0)


def _sequence(frames: int = 24) -> list:
    scene = syn.SyntheticScene(dense_dim=D, semantic_dim=E, voxel_size=VS, seed=5, row=6)
    scene.add_objects(20)
    return [scene.observe(k, scene.neighbourhood(8), split_prob=0.2) for k in range(frames)]


@pytest.mark.parametrize("up", ["auto", (0.0, 0.0, 1.0)])
@pytest.mark.parametrize("k", [4, 12])
def test_a_resumed_mapper_continues_the_stored_axis(up: object, k: int) -> None:
    graphs = _sequence()
    cfg = MappingConfig(up=up)
    straight = Mapper(_spec(), cfg)
    deltas = [straight.integrate(g) for g in graphs]
    assert deltas[0].up is not None and deltas[0].up.source == ("estimated" if up == "auto" else "given")
    assert straight.state().up is not None
    first = Mapper(_spec(), cfg)
    for g in graphs[: k + 1]:
        first.integrate(g)
    resumed = Mapper(_spec(), cfg, first.state())
    for g, d in zip(graphs[k + 1 :], deltas[k + 1 :], strict=True):
        assert delta_diffs(resumed.integrate(g), d) == []
    assert state_diffs(resumed.state(), straight.state()) == []
    # Without the stored axis an auto map re-estimates at once, off the schedule: the deltas say so.
    if up == "auto":
        lost = Mapper(_spec(), cfg, _without_up(first.state()))
        assert any(
            delta_diffs(lost.integrate(g), d) for g, d in zip(graphs[k + 1 :], deltas[k + 1 :], strict=True)
        )


def _without_up(state):  # type: ignore[no-untyped-def]
    import dataclasses

    return dataclasses.replace(state, up=None)
