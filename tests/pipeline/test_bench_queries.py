"""``ssg bench queries``' look at the map: observation counts and the sheet of every object's crop."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from service.bench.queries import object_sheet, observation_counts, sheet_path, table_rows
from service.eval.queries import QueryResult


def _obj(i: int, n_obs: int, cells: int) -> SimpleNamespace:
    return SimpleNamespace(id=f"m:O{i}", n_obs=n_obs, voxels=np.zeros((cells, 3), np.int32))


def test_observation_counts_bins_objects_by_how_often_they_were_seen() -> None:
    objs = [_obj(i, n, 10) for i, n in enumerate([1, 1, 2, 3, 5, 6, 40])]
    assert observation_counts(objs) == {"1": 2, "2": 1, "3-5": 2, "6+": 2}
    assert observation_counts([]) == {"1": 0, "2": 0, "3-5": 0, "6+": 0}


def test_sheet_tiles_every_object_most_cells_first(tmp_path: Path) -> None:
    # Frame k is a flat colour (k * 15 in red); object i's view is frame i, so a tile's colour says whose it is.
    frames = [
        SimpleNamespace(frame_idx=k, rgb=np.full((60, 80, 3), (k * 15, 0, 0), np.uint8)) for k in range(13)
    ]
    objs = [_obj(i, 1 + i, 100 + 10 * i) for i in range(13)]  # O12 has the most cells
    views = {o.id: (i, (10, 10, 50, 40)) for i, o in enumerate(objs)}
    out = tmp_path / "sheet.png"
    object_sheet(out, objs, views, frames)
    img = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert img.shape == (2 * 96, 12 * 96, 3)  # 13 tiles: two rows of 12, the last padded
    first, second, last = img[48, 48], img[48, 96 + 48], img[96 + 48, 48]
    assert first[0] == 12 * 15 and second[0] == 11 * 15 and last[0] == 0  # O12, O11, ..., O0
    assert not img[96 + 20 :, 96 + 8 : 2 * 96 - 8].any()  # the padding tile is black


def test_sheet_path_names_one_file_per_preset() -> None:
    assert sheet_path(Path("var/kitchen.png"), "mobilesam") == Path("var/kitchen_mobilesam.png")
    assert sheet_path(Path("var/kitchen"), "offline") == Path("var/kitchen_offline.png")


def test_table_rows_give_each_labels_rank_then_the_maps_totals() -> None:
    results = [
        QueryResult("table", "a table", 1, ("m:O1",), (0.69,), 0.14),
        QueryResult("keyboard", "a keyboard", None, ("m:O2",), (0.6,), 0.5),
    ]
    fig = {
        "found_top_k": 1,
        "labels": 2,
        "objects": 7,
        "retired": {"merged": 3, "spurious": 2, "pruned": 1},
        "observations": {"1": 1, "2": 2, "3-5": 0, "6+": 4},
    }
    rows = table_rows("mobilesam", {"results": results, "fps": 0.5}, fig, 3)
    assert rows[0] == ["mobilesam", "table", "a table", 1, "0.14", "0.69"]
    assert rows[1][3] == "-"
    assert [r[2:4] for r in rows[2:]] == [
        ["top-3 found", "1/2"],
        ["objects in the map", 7],
        ["objects pruned / spurious", "1 / 2"],
        ["objects seen 1 / 2 / 3-5 / 6+ times", "1 / 2 / 0 / 4"],
        ["frames/s", "0.50"],
    ]


def test_the_benchs_up_reaches_the_support_split_and_the_mappers_predicates() -> None:
    from service.bench.queries import configs

    cfg, mapping = configs("offline", 1, (0.0, -1.0, 0.0), [])
    assert cfg.support_split.up == (0.0, -1.0, 0.0) and mapping.up == (0.0, -1.0, 0.0)
    assert cfg.torch_threads == 1 and mapping.predicates.type == "gnn"  # the preset's own mapping defaults
    # A --set that names the mapper's up wins over --up; no --up leaves both as the preset has them.
    _, mapping = configs("offline", 1, (0.0, -1.0, 0.0), ["mapping.up=auto"])
    assert mapping.up == "auto"
    cfg, mapping = configs("offline", 1, None, [])
    assert mapping.up is None
