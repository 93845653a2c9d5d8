"""Tiny sequence and result fixtures generated in the tests."""

import numpy as np

from cari4d.core.types import Camera, Frame, HOITrack, HumanTrack, ObjectTrack


def tiny_camera(w=32, h=24) -> Camera:
    return Camera(30.0, 30.0, (w - 1) / 2, (h - 1) / 2, w, h, 30.0)


def tiny_frames(T=4, w=32, h=24, depth=True):
    rng = np.random.default_rng(0)
    for t in range(T):
        rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        d = np.full((h, w), 1.5 + 0.01 * t, np.float32) if depth else None
        om = np.zeros((h, w), bool)
        om[5:10, 5 + t : 12 + t] = True
        hm = np.zeros((h, w), bool)
        hm[12:20, 10:20] = True
        yield Frame(index=t, rgb=rgb, depth=d, object_mask=om, human_mask=hm)


def tiny_track(T=5, V=7, J=4) -> HOITrack:
    rng = np.random.default_rng(1)
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = rng.normal(size=(T, 3))
    obj = ObjectTrack(vertices=rng.normal(size=(8, 3)), faces=np.array([[0, 1, 2], [2, 3, 4]]), pose=pose,
                      visibility=np.linspace(0, 1, T), symmetry="continuous:z")
    human = HumanTrack(vertices=rng.normal(size=(T, V, 3)).astype(np.float32), faces=np.array([[0, 1, 2]]),
                       joints=rng.normal(size=(T, J, 3)), joint_names=[f"j{i}" for i in range(J)],
                       params={"transl": rng.normal(size=(T, 3))})
    return HOITrack(frames=np.arange(T), object=obj, human=human, contacts=rng.uniform(size=(T, 2)),
                    extras={"timing_total": np.asarray(1.5)})
