import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.io.results import SCHEMA_VERSION, load_result, save_result, track_to_arrays

from fixtures_io import tiny_track


def test_round_trip_keeps_every_array(tmp_path):
    track = tiny_track()
    save_result(tmp_path / "r.npz", track)
    back = load_result(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.object.pose, track.object.pose)
    np.testing.assert_array_equal(back.human.vertices, track.human.vertices)
    np.testing.assert_array_equal(back.contacts, track.contacts)
    np.testing.assert_array_equal(back.object.visibility, track.object.visibility)
    assert back.human.joint_names == track.human.joint_names
    assert back.object.symmetry == "continuous:z"
    assert back.human.body_model == "anny"
    np.testing.assert_array_equal(back.human.params["transl"], track.human.params["transl"])
    assert float(back.extras["timing_total"]) == 1.5
    with np.load(tmp_path / "r.npz") as z:
        assert int(z["schema_version"]) == SCHEMA_VERSION
        assert z["human_vertices"].dtype == np.float32
        assert "body_params_transl" in z.files


def test_inconsistent_shapes_are_refused(tmp_path):
    track = tiny_track()
    track.contacts = track.contacts[:-1]
    with pytest.raises(InputError, match="contacts"):
        save_result(tmp_path / "r.npz", track)


def test_missing_file_and_not_a_result(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_result(tmp_path / "nope.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputError, match="missing the keys"):
        load_result(tmp_path / "other.npz")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a readable"):
        load_result(tmp_path / "bad.npz")


def test_newer_schema_is_refused(tmp_path):
    d = track_to_arrays(tiny_track())
    d["schema_version"] = np.asarray(SCHEMA_VERSION + 1)
    np.savez(tmp_path / "new.npz", **d)
    with pytest.raises(InputError, match="newer"):
        load_result(tmp_path / "new.npz")


def test_subset_and_posed_vertices():
    track = tiny_track()
    sub = track.subset(np.array([1, 3]))
    assert sub.num_frames == 2
    np.testing.assert_array_equal(sub.object.pose[1], track.object.pose[3])
    pv = track.object.posed_vertices()
    np.testing.assert_allclose(pv[2], track.object.vertices + track.object.pose[2, :3, 3])
