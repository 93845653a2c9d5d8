"""Tiny scene for the visual-output tests: a box "body" and a smaller box "object" in front of it."""

import numpy as np

from cari4d.core.types import Camera, Frame, HOITrack, HumanTrack, ObjectTrack

JOINT_NAMES = ["pelvis", "wrist.L", "wrist.R", "kp_palm.L", "kp_palm.R"]


def box(size, centre=(0.0, 0.0, 0.0)):
    import trimesh

    m = trimesh.creation.box(extents=size)
    return np.asarray(m.vertices) + np.asarray(centre), np.asarray(m.faces)


def make_track(T=4, seed=0) -> HOITrack:
    """T frames: a 0.5 x 1.0 x 0.3 m body box at z = 3 m drifting along x, a 0.2 m object cube at
    z = 2 m (object frame centred), rotating about y; left hand in contact in odd frames."""
    rng = np.random.default_rng(seed)
    bv, bf = box((0.5, 1.0, 0.3))
    shift = np.stack([0.02 * np.arange(T), np.zeros(T), np.full(T, 3.0)], -1)
    human_v = (bv[None] + shift[:, None]).astype(np.float32)
    joints = np.stack([shift, shift + [0.3, 0.1, -0.2], shift + [-0.3, 0.1, -0.2],
                       shift + [0.3, -0.3, -0.2], shift + [-0.3, -0.3, -0.2]], 1)
    ov, of = box((0.2, 0.2, 0.2))
    pose = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
        a = 0.2 * t
        pose[t, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        pose[t, :3, 3] = [0.25, 0.1, 2.0]
    contacts = np.zeros((T, 2))
    contacts[1::2, 0] = 0.9
    contacts[:, 1] = rng.uniform(0, 0.4, T)
    obj = ObjectTrack(vertices=ov, faces=of, pose=pose, visibility=np.linspace(1, 0.5, T),
                      reliable=np.ones(T, bool))
    human = HumanTrack(vertices=human_v, faces=bf, joints=joints, joint_names=list(JOINT_NAMES),
                       params={"transl": shift})
    return HOITrack(frames=np.arange(T), object=obj, human=human, contacts=contacts)


class ListReader(list):
    """A list of Frames with a camera, like a SequenceReader."""

    def __init__(self, frames, camera):
        super().__init__(frames)
        self.camera = camera


def make_reader(T=4, w=64, h=48, depth=True) -> ListReader:
    cam = Camera.from_fov(w, h, 60.0, fps=10.0)
    frames = []
    for t in range(T):
        om = np.zeros((h, w), bool)
        om[20:30, 35:45] = True
        d = np.full((h, w), 2.5, np.float32) if depth else None
        frames.append(Frame(t, np.zeros((h, w, 3), np.uint8), d, om, ~om))
    return ListReader(frames, cam)
