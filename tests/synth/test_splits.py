"""Named splits: every entry's own settings reach the generator, whichever path generates it."""

from __future__ import annotations

import pytest

from cari4d.synth import generate


@pytest.fixture
def calls(monkeypatch):
    seen = []

    def fake(out_dir, **kw):
        seen.append((out_dir, kw))
        return out_dir

    monkeypatch.setattr(generate, "generate_sequence", fake)
    return seen


def test_a_split_entry_passes_its_view_and_turn_angle(calls, tmp_path):
    arm = next(s for s in generate.SPLITS["synth-bench"] if s.get("view") == "arm")
    flip = generate.SPLITS["synth-flip"][0]
    generate.generate_spec(arm, tmp_path / "a")
    generate.generate_spec(flip, tmp_path / "b")
    (_, kw_arm), (_, kw_flip) = calls
    assert kw_arm["view"] == "arm" and "cfg" not in kw_arm
    assert kw_flip["cfg"].motion.turn_deg == 180.0 and kw_flip["interaction"] == "turn"
    assert (kw_arm["seed"], kw_arm["frames"]) == (arm["seed"], arm["frames"])


def test_the_benchmark_generates_a_missing_sequence_with_its_entry(calls, tmp_path):
    from cari4d.apps.benchmark import split_sequences

    split_sequences("synth-bench", tmp_path, only=["13"])
    split_sequences("synth-flip", tmp_path, only=["00"])
    assert calls[0][1]["view"] == "arm" and calls[1][1]["cfg"].motion.turn_deg == 180.0
    assert calls[1][0] == tmp_path / "synth-flip" / "00_box_flip"
