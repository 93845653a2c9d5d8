"""Which sequences `cari4d benchmark` runs: folders, named splits, --only and --limit."""

import pytest

from cari4d.core.errors import InputError
from cari4d.apps.benchmark import split_sequences


def test_only_picks_sequences_by_name_or_number(tmp_path):
    for name in ("00_box_lift_carry", "02_bottle_one_hand", "09_bucket_lift_carry", "notes"):
        (tmp_path / name).mkdir()
        if name != "notes":
            (tmp_path / name / "camera.json").write_text("{}")
    names = lambda seqs: [p.name for p in seqs]  # noqa: E731
    assert names(split_sequences(str(tmp_path), tmp_path)) == ["00_box_lift_carry", "02_bottle_one_hand",
                                                                "09_bucket_lift_carry"]
    assert names(split_sequences(str(tmp_path), tmp_path, only=["09", "00_box_lift_carry"])) == [
        "00_box_lift_carry", "09_bucket_lift_carry"]
    assert names(split_sequences(str(tmp_path), tmp_path, limit=1, only=["02", "09"])) == ["02_bottle_one_hand"]
    with pytest.raises(InputError):  # "0" is not a whole leading number of any of them
        split_sequences(str(tmp_path), tmp_path, only=["0"])


def test_only_that_matches_nothing_names_the_choices(tmp_path):
    with pytest.raises(InputError, match="matches no sequence of synth-bench .*00_box_lift_carry"):
        split_sequences("synth-bench", tmp_path, only=["99"])
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "camera.json").write_text("{}")
    with pytest.raises(InputError, match="no sequence folders .* named 7"):
        split_sequences(str(tmp_path), tmp_path, only=["7"])
