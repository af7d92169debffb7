"""The benchmarks' scene cache: a sequence whose generation was cut short is generated again."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.bench.scenes import SceneKey, sequence_dir


def test_an_interrupted_generation_is_redone_and_a_complete_one_reused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.sources.sim as sim

    calls: list[Path] = []

    def fake_generate(out: Path, **kwargs: object) -> None:
        calls.append(out)
        (out / "meta.json").write_text("{}")

    monkeypatch.setattr(sim, "generate", fake_generate)
    key = SceneKey(seed=5, noise=1, frames=2)
    seq = tmp_path / key.name / "seq"
    (seq / "gt").mkdir(parents=True)
    (seq / "gt" / "relations.json").write_text("[]")  # written before the frames: the run was cut short here
    assert sequence_dir(key, tmp_path) == seq
    assert calls == [seq]
    assert sequence_dir(key, tmp_path) == seq  # meta.json, the generator's last file, is there now
    assert calls == [seq]
