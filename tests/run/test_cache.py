"""The stage cache: exact round trips of every stage output type, no code execution from a run
folder, and one warning line (then a recompute) for every kind of unusable file."""

import json
import logging
import pickle
import zipfile
from dataclasses import dataclass, fields, is_dataclass

import numpy as np
import pytest
import torch

from cari4d.core.errors import InputError
from cari4d.perception.camera_motion import CameraMotion
from cari4d.perception.human_pose import HumanObservations
from cari4d.perception.object_mesh import ObjectMesh
from cari4d.run import cache as cache_mod
from cari4d.run.cache import CACHE_FORMAT, StageCache
from cari4d.run.cache_codec import CACHEABLE_DATACLASSES, UncacheableType, type_name
from cari4d.object.selection import SelectionResult
from cari4d.run.object_masks import ObjectMasks
from cari4d.run.stages import DepthOutput, HumanOutput, JointOutput, MetricObject, RefineOutput, ScaleOutput


def _same(a, b) -> bool:
    """Equal in type and value, recursively (arrays: dtype, shape, values, writeable)."""
    if type(a) is not type(b):
        return False
    if is_dataclass(a):
        return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return (a.dtype == b.dtype and a.shape == b.shape and b.flags.writeable
                and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and a.requires_grad == b.requires_grad and torch.equal(a.detach(), b.detach())
    if isinstance(a, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


def _mesh(rng) -> ObjectMesh:
    return ObjectMesh(rng.normal(size=(50, 3)), rng.integers(0, 50, (96, 3)),
                      rng.integers(0, 255, (50, 3)).astype(np.uint8), normalized=True, frame0_pose=np.eye(4))


def stage_outputs(T=7, H=12, W=16):
    """One output of every stage, with every field type the stages return."""
    rng = np.random.default_rng(3)
    params = {"global_orient": rng.normal(size=(T, 3)).astype(np.float32),
              "body_pose": rng.normal(size=(T, 21, 3)).astype(np.float32),
              "shape": rng.normal(size=(1, 6)).astype(np.float32)}
    obs = HumanObservations.empty(T)
    obs.person_mask = rng.random((T, H, W)) > 0.5
    obs.long_gaps = [(1, 4), (5, 7)]
    obs.extras = {"pose3d_cam": rng.normal(size=(T, 33, 3)).astype(np.float32)}
    source = np.array(["register", "track", "jump", "", "reregister:2", "backward", "top1"], dtype=object)
    sel = SelectionResult(np.tile(np.eye(4), (T, 1, 1)), rng.random(T), rng.random(T) > 0.3,
                          rng.integers(-1, 5, T), [{"gap_start": 2, "target": None, "chain": 0}], rng.random(T),
                          source)
    return {
        "depth": DepthOutput(rng.random((T, H, W)).astype(np.float32), "unidepth"),
        "depth_body": DepthOutput(None, "body", rng.normal(size=(T, 2, 3)), rng.random(T)),
        "human_observe": obs,
        "object_masks": ObjectMasks(np.packbits(rng.random((T, H, W)) > 0.5, axis=-1), W, 2, "box",
                                    rng.random(T) > 0.8, {"lost_frames": 1, "start_area_px": 40}),
        "object_masks_sequence": ObjectMasks(None, W, 0, "sequence"),
        "object_shape": _mesh(rng),
        "scale": ScaleOutput(_mesh(rng), 0.43, [(np.float64(0.4), 0.81), (0.5, float("nan"))], True),
        "scale_provisional": ScaleOutput(_mesh(rng), 0.43, [], False, True, {"anchor": "person", "guess": 0.4}),
        "camera_motion": CameraMotion(rng.normal(size=(T, 4, 4)), rng.random(T) > 0.1, "background",
                                      {"keyframes": 2, "max_shift_px": 3.5}),
        "camera_motion_still": CameraMotion.still(T, "none", {"reason": "no background depth"}),
        "object_track": sel,
        "object_metric": MetricObject(_mesh(rng), 0.5, np.tile(np.eye(4), (T, 1, 1)), 1.1, {"hand_frames": 12}),
        "human_fit": HumanOutput(params, rng.random(T) > 0.2, {}),
        "human_align": HumanOutput(params, rng.random(T) > 0.2, {"offset_mean": [0.1, -0.2, 1e-300],
                                                                  "scale": 0.97, "fell_back": False, "reason": ""}),
        "refine": RefineOutput(params, np.tile(np.eye(4), (T, 1, 1)), None, False, None),
        "contacts": rng.random((T, 2)),
        "joint_opt": JointOutput(params, np.asfortranarray(rng.normal(size=(T, 4, 4))),
                                 {"total": rng.random(300).tolist(), "step": [float(i) for i in range(300)],
                                  "short": [1.0, float("inf")]},
                                 {"loop": 1.25, 3: np.float32(2.5)}, 300),
    }


@pytest.mark.parametrize("stage", list(stage_outputs()))
def test_every_stage_output_round_trips_exactly(tmp_path, stage):
    value = stage_outputs()[stage]
    cache = StageCache(tmp_path)
    cache.save(stage, "k1", value)
    assert _same(value, cache.load(stage, "k1"))


def test_other_types_round_trip_exactly(tmp_path):
    value = {"t": (1, "a", None, True), 0: np.int16(-3), "u": np.str_("x"), "b": np.bool_(True),
             "tensor": torch.arange(6.0).reshape(2, 3).requires_grad_(), "empty": np.zeros((0, 3)),
             "scalar_array": np.asarray(7), "text": np.array(["ab", "c"]), "no_strings": np.array([], dtype=object),
             "nested": [[1.5, -0.0], {"deep": ()}]}
    StageCache(tmp_path).save("contacts", "k", value)
    assert _same(value, StageCache(tmp_path).load("contacts", "k"))


def test_every_allow_listed_type_is_a_stage_output_dataclass():
    known = {type_name(type(v)) for v in stage_outputs().values()} | {type_name(ObjectMesh)}
    assert set(CACHEABLE_DATACLASSES) == known - {type_name(np.ndarray)}


@dataclass
class _NewOutput:
    x: int


@pytest.mark.parametrize("value, where", [
    (_NewOutput(1), "output is a .*_NewOutput"),
    ({"a": {1, 2}}, r"output\['a'\] is a builtins:set"),
    ({("a", 1): 1.0}, "output has a key of type tuple"),
    ([np.array([1, "a"], dtype=object)], r"output\[0\] is a numpy array of object with non-string"),
    (ScaleOutput(object(), 1.0, [], False), "output.mesh is a builtins:object"),
    (torch.zeros(2, dtype=torch.bfloat16), "bfloat16"),
])
def test_a_type_the_cache_does_not_encode_fails_at_save_and_writes_nothing(tmp_path, value, where):
    with pytest.raises(UncacheableType, match=where):
        StageCache(tmp_path).save("contacts", "k", value)
    assert list(tmp_path.iterdir()) == []


class _RunsCode:
    """Unpickling this creates a file: the proof that a cache load executed code."""

    marker = None

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@pytest.fixture
def planted(tmp_path):
    _RunsCode.marker = tmp_path / "CODE_RAN"
    return tmp_path / "cache", _RunsCode.marker


def test_a_planted_pickle_is_never_loaded(planted, caplog):
    root, marker = planted
    root.mkdir()
    (root / "contacts.pkl").write_bytes(pickle.dumps(("k", _RunsCode())))  # the old format, key and all
    with caplog.at_level(logging.WARNING):
        assert StageCache(root).load("contacts", "k") is None
        assert StageCache(root).load("joint_opt", "k") is None
    assert not marker.exists()
    assert len(caplog.records) == 1 and "never loaded because a pickle can run code" in caplog.messages[0]


def test_an_object_array_in_a_cache_file_is_refused_unread(planted, caplog):
    root, marker = planted
    root.mkdir()
    path = root / "contacts.npz"
    np.savez(path, a0=np.array([_RunsCode()], dtype=object))  # np.savez pickles object arrays
    meta = {"format": CACHE_FORMAT, "stage": "contacts", "key": "k", "tree": {"$": "array", "name": "a0"}}
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("meta.json", json.dumps(meta))
    with caplog.at_level(logging.WARNING):
        assert StageCache(root).load("contacts", "k") is None
    assert not marker.exists()
    assert len(caplog.records) == 1 and "holds Python objects" in caplog.messages[0]


def test_the_key_is_compared_before_any_array_is_read(tmp_path, monkeypatch):
    StageCache(tmp_path).save("human_observe", "old", stage_outputs()["human_observe"])
    reads = []
    real = cache_mod._read_stored_array
    monkeypatch.setattr(cache_mod, "_read_stored_array", lambda f, info: reads.append(info) or real(f, info))
    assert StageCache(tmp_path).load("human_observe", "new") is None
    assert reads == []
    assert StageCache(tmp_path).load("human_observe", "old") is not None
    with zipfile.ZipFile(StageCache(tmp_path).path("human_observe")) as zf:
        assert len(reads) == len([n for n in zf.namelist() if n.endswith(".npy")]) == 10


def _rewrite_meta_text(path, change):
    """The cache file at ``path`` with its meta.json text passed through ``change`` (arrays kept)."""
    with zipfile.ZipFile(path) as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    text = change(members.pop("meta.json").decode())
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("meta.json", text)
        for name, data in members.items():
            zf.writestr(name, data)


def _rewrite_meta(path, change):
    _rewrite_meta_text(path, lambda text: json.dumps(change(json.loads(text))))


def _renamed_field(meta):
    fields_ = meta["tree"]["fields"]
    fields_["scale_factor"] = fields_.pop("scale")
    return meta


def _forged_shape(path):
    """A header that claims more data than the member holds (same header length, CRC left stale)."""
    data = path.read_bytes()
    assert b"'shape': (50, 3)" in data
    path.write_bytes(data.replace(b"'shape': (50, 3)", b"'shape': (99, 3)"))


CORRUPTIONS = {
    "zero bytes": (lambda p: p.write_bytes(b""), "cannot be read"),
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:-40]), "cannot be read"),
    "text": (lambda p: p.write_text("hello"), "cannot be read"),
    "meta not JSON": (lambda p: _rewrite_meta_text(p, lambda t: t[:-5]), "cannot be read (JSONDecodeError"),
    "meta a list": (lambda p: _rewrite_meta(p, lambda m: [m]), "meta.json is not an object"),
    "newer format": (lambda p: _rewrite_meta(p, lambda m: {**m, "format": CACHE_FORMAT + 1}),
                     f"cache format {CACHE_FORMAT + 1} and this cari4d reads format {CACHE_FORMAT}"),
    "another stage": (lambda p: _rewrite_meta(p, lambda m: {**m, "stage": "contacts"}), "other settings"),
    "other key": (lambda p: _rewrite_meta(p, lambda m: {**m, "key": "zzz"}), "other settings"),
    "changed dataclass": (lambda p: _rewrite_meta(p, _renamed_field), "does not match this version's scale output"),
    "type not allow-listed": (lambda p: _rewrite_meta(p, lambda m: {**m, "tree": {**m["tree"], "type": "os:system"}}),
                              "'os:system' is not a cacheable stage output"),
    "unknown tag": (lambda p: _rewrite_meta(p, lambda m: {**m, "tree": {"$": "pickle", "data": "..."}}),
                    "unknown tag 'pickle'"),
    "missing array": (lambda p: _rewrite_meta(p, lambda m: {**m, "tree": {"$": "array", "name": "a99"}}),
                      "array 'a99' is missing"),
    "forged array header": (_forged_shape, "header that does not match its size"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_an_unusable_cache_file_is_one_warning_and_a_recompute(tmp_path, caplog, name):
    corrupt, reason = CORRUPTIONS[name]
    value = stage_outputs()["scale"]
    cache = StageCache(tmp_path)
    cache.save("scale", "k", value)
    corrupt(cache.path("scale"))
    with caplog.at_level(logging.WARNING):
        assert cache.load("scale", "k") is None
    assert len(caplog.records) == 1, caplog.messages
    assert reason in caplog.messages[0] and caplog.messages[0].endswith("recomputing scale.")
    assert "\n" not in caplog.messages[0]
    if name != "other key":  # read() serves any key
        with pytest.raises(InputError, match="cannot be used"):
            cache.read("scale")
    cache.save("scale", "k", value)  # the recomputed stage replaces the file
    assert _same(value, cache.load("scale", "k"))


def test_read_ignores_the_key_and_names_a_missing_stage(tmp_path):
    cache = StageCache(tmp_path)
    cache.save("contacts", "any", np.ones((3, 2)))
    np.testing.assert_array_equal(cache.read("contacts"), np.ones((3, 2)))
    with pytest.raises(InputError, match="joint_opt.npz is missing: run `cari4d run`"):
        cache.read("joint_opt")


def test_what_a_stage_writes_into_its_config_is_not_part_of_the_key():
    """The body fit records its timings in its config: a later window of a long video (or the next
    sequence of a batch) copies that config, and its cached stages must still be found."""
    from dataclasses import replace

    from cari4d.human.fit import HumanFitConfig
    from cari4d.run.cache import stage_key

    clean = HumanFitConfig()
    used = replace(HumanFitConfig(), timings={"total": 1.25})
    assert stage_key("human_fit", {"human_fit": used}, [], "f") == stage_key("human_fit", {"human_fit": clean}, [], "f")
    assert stage_key("human_fit", {"human_fit": replace(clean, steps=7)}, [], "f") != \
        stage_key("human_fit", {"human_fit": clean}, [], "f")
