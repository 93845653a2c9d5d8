"""Real motion capture for the synthetic people: DeepMimic clips retargeted to the body model.

The clips (``cari4d/data/mocap``, credits there) are humanoid3d skeletons whose rest pose has every
joint frame aligned with the world (x forward, y up, z right) and the arms hanging down. The body
model's pose rotations are also world-aligned at rest (each is a rotation vector in the canonical
frame: x left, y down, z backwards), so a clip transfers by changing axes (``C``) and by one fixed
rotation per limb bone that turns the body model's rest direction (an A-pose, forearms bent) onto
the clip's (down). The spine's one chest joint is spread over the model's three spine bones, the
neck over neck and head. Nothing here is fitted, so the retargeted motion keeps the recording's
own smoothness.

A walking clip drives the locomotion of a script: the gait phase advances with the distance the
script's root path covers, and the gait blends to the standing pose (the clip's rest with arms
down) as the speed falls (``gait``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from cari4d.synth.script import rotvec_to_mat as exp_map
from cari4d.synth.script import rz as _rz

CLIPS = ("walk", "walk_forward", "turn_left", "turn_right")
LOCOMOTION = ("walk", "walk_forward")

# Columns of a DeepMimic frame: name -> (first column, size); 4 = quaternion (w, x, y, z), 1 = a
# revolute angle about the joint's z axis.
_LAYOUT = {"root": (4, 4), "chest": (8, 4), "neck": (12, 4),
           "hip.R": (16, 4), "knee.R": (20, 1), "ankle.R": (21, 4), "shoulder.R": (25, 4), "elbow.R": (29, 1),
           "hip.L": (30, 4), "knee.L": (34, 1), "ankle.L": (35, 4), "shoulder.L": (39, 4), "elbow.L": (43, 1)}
JOINTS = tuple(_LAYOUT)
# Clip axes -> the body model's canonical axes (x left = -z, y down = -y, z backwards = -x).
C = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
# Clip world (y up) -> the generator's world (z up): (x, y, z) -> (x, -z, y).
W = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
LEG_LENGTH = 0.421546 + 0.409870  # the clip skeleton's hip-knee and knee-ankle offsets, metres


@dataclass
class Clip:
    name: str
    fps: float
    root_pos: np.ndarray  # (N, 3) clip world, metres
    rot: dict  # joint -> (N, 3, 3) local rotations in the clip's axes (root: world)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (q / np.linalg.norm(q, axis=-1, keepdims=True)).T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)


def _ry(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2], R[..., 1, 1] = c, s, -s, c, 1.0
    return R


def log_map(R: np.ndarray) -> np.ndarray:
    import roma
    import torch

    return roma.rotmat_to_rotvec(torch.as_tensor(R, dtype=torch.float64)).numpy()


@lru_cache(maxsize=None)
def load_clip(name: str) -> Clip:
    """One shipped clip (``CLIPS``) as rotation matrices."""
    if name not in CLIPS:
        raise ValueError(f"unknown motion clip {name!r}; choose one of {', '.join(CLIPS)}")
    text = resources.files("cari4d").joinpath("data", "mocap", f"{name}.json").read_text()
    F = np.asarray(json.loads(text)["Frames"], float)
    rot = {}
    for j, (c, n) in _LAYOUT.items():
        rot[j] = _quat_to_mat(F[:, c:c + 4]) if n == 4 else _rz(F[:, c])
    return Clip(name, 1.0 / float(F[0, 0]), F[:, 1:4].copy(), rot)


@dataclass
class Cycle:
    """A clip closed into one seamless gait cycle, heading removed: rotations (N, 3, 3) of every
    joint, the root's rotation about its direction of travel and its offset from a uniform walk."""

    rot: dict
    root_offset: np.ndarray  # (N, 3) clip axes: root position minus the uniform forward motion
    stride: float  # metres per cycle (clip skeleton)
    fps: float


@lru_cache(maxsize=None)
def gait_cycle(name: str) -> Cycle:
    """All but the clip's last frame as a cycle: the mismatch between the last frame and the first is
    spread linearly over the cycle (per joint, on the rotation's log), so phase 1 meets phase 0."""
    clip = load_clip(name)
    N = len(clip.root_pos) - 1
    s = np.arange(N)[:, None] / N
    disp = clip.root_pos[-1] - clip.root_pos[0]
    yaw = np.arctan2(-disp[2], disp[0])  # the direction of travel as a rotation about y
    unyaw = _ry(-yaw)
    rot = {}
    for j, R in clip.rot.items():
        R = unyaw @ R if j == "root" else R
        fix = log_map(np.swapaxes(R[N], -1, -2) @ R[0])  # frame N should repeat frame 0
        rot[j] = R[:N] @ exp_map(s * fix[None])
    pos = clip.root_pos @ unyaw.T
    stride = float(np.hypot(disp[0], disp[2]))
    uniform = pos[0] + np.outer(np.arange(N + 1) / N, pos[N] - pos[0])
    off = (pos - uniform)[:N]
    return Cycle(rot, off - off.mean(0), stride, clip.fps)


def _sample(x: np.ndarray, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    N = len(x)
    u = (np.asarray(phase) % 1.0) * N
    i0 = np.floor(u).astype(int) % N
    return i0, (i0 + 1) % N, u - np.floor(u)


def gait(cycle: Cycle, phase: np.ndarray, amp: np.ndarray) -> tuple[dict, np.ndarray]:
    """Rotations (T, 3, 3) of every clip joint at gait ``phase`` (T,) in cycles, each scaled
    towards the rest pose by ``amp`` (T,) in [0, 1]; and the root offset (T, 3) scaled likewise."""
    i0, i1, f = _sample(cycle.root_offset, phase)
    out = {}
    for j, R in cycle.rot.items():
        d = log_map(np.swapaxes(R[i0], -1, -2) @ R[i1])
        r = log_map(R[i0] @ exp_map(f[:, None] * d))
        out[j] = exp_map(r * np.asarray(amp)[:, None])
    off = cycle.root_offset[i0] * (1 - f[:, None]) + cycle.root_offset[i1] * f[:, None]
    return out, off * np.asarray(amp)[:, None]


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` to direction ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


class Retarget:
    """Clip rotations -> the body model's pose for one body (its rest directions)."""

    LIMBS = {"upperarm01": "lowerarm01", "lowerarm01": "wrist", "upperleg01": "lowerleg01",
             "lowerleg01": "foot"}

    def __init__(self, joint_names, pose_names, rest_joints: np.ndarray, abduction: float = 0.12):
        """``rest_joints`` (J, 3) canonical-frame joints of the body at rest; ``abduction`` (rad)
        opens the hanging arms away from the hips."""
        j = {n: i for i, n in enumerate(joint_names)}
        down = C @ np.array([0.0, -1.0, 0.0])
        self.S = {}
        for s in ("L", "R"):
            for a, b in self.LIMBS.items():
                self.S[f"{a}.{s}"] = _align(rest_joints[j[f"{b}.{s}"]] - rest_joints[j[f"{a}.{s}"]], down)
        # Arms open about the clip's forward axis (x): the left arm (-z side) towards -z.
        self.abd = {"L": _rx(-abduction), "R": _rx(abduction)}
        self.pose_names = list(pose_names)
        self.leg_scale = float(np.linalg.norm(rest_joints[j["lowerleg01.L"]] - rest_joints[j["upperleg01.L"]])
                               + np.linalg.norm(rest_joints[j["foot.L"]] - rest_joints[j["lowerleg01.L"]])) / LEG_LENGTH

    def __call__(self, rot: dict) -> tuple[np.ndarray, np.ndarray]:
        """(pose (T, P, 3) rotation vectors, root (T, 3, 3) canonical-frame root rotation)."""
        conv = lambda R: C @ R @ C.T  # noqa: E731
        chest = log_map(conv(rot["chest"]))
        neck = log_map(conv(rot["neck"]))
        A = {"spine05": exp_map(chest / 3), "spine03": exp_map(2 * chest / 3), "spine01": exp_map(chest)}
        A["neck01"] = A["spine01"] @ exp_map(neck / 2)
        A["head"] = A["spine01"] @ exp_map(neck)
        for s in ("L", "R"):
            A[f"clavicle.{s}"] = A[f"shoulder01.{s}"] = A["spine01"]
            arm = rot["chest"] @ rot[f"shoulder.{s}"] @ self.abd[s]
            A[f"upperarm01.{s}"] = conv(arm) @ self.S[f"upperarm01.{s}"]
            A[f"lowerarm01.{s}"] = conv(arm @ rot[f"elbow.{s}"]) @ self.S[f"lowerarm01.{s}"]
            A[f"wrist.{s}"] = A[f"lowerarm01.{s}"]
            leg = rot[f"hip.{s}"]
            A[f"upperleg01.{s}"] = conv(leg) @ self.S[f"upperleg01.{s}"]
            A[f"lowerleg01.{s}"] = conv(leg @ rot[f"knee.{s}"]) @ self.S[f"lowerleg01.{s}"]
            A[f"foot.{s}"] = conv(leg @ rot[f"knee.{s}"] @ rot[f"ankle.{s}"]) @ self.S[f"lowerleg01.{s}"]
        T = len(chest)
        eye = np.broadcast_to(np.eye(3), (T, 3, 3))
        pose = np.zeros((T, len(self.pose_names), 3))
        for i, n in enumerate(self.pose_names):
            parent = A.get(_PARENT[n], eye)  # the root's is the identity
            pose[:, i] = log_map(np.swapaxes(parent, -1, -2) @ A[n])
        return pose, conv(rot["root"])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


# The nearest posed ancestor of each posed bone of the body model.
_PARENT = {"spine05": "root", "spine03": "spine05", "spine01": "spine03", "neck01": "spine01",
           "head": "neck01", "upperleg01.L": "root", "upperleg01.R": "root"}
for _s in ("L", "R"):
    _PARENT.update({f"clavicle.{_s}": "spine01", f"shoulder01.{_s}": f"clavicle.{_s}",
                    f"upperarm01.{_s}": f"shoulder01.{_s}", f"lowerarm01.{_s}": f"upperarm01.{_s}",
                    f"wrist.{_s}": f"lowerarm01.{_s}", f"lowerleg01.{_s}": f"upperleg01.{_s}",
                    f"foot.{_s}": f"lowerleg01.{_s}"})


def play(clip: Clip, retarget: Retarget) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The clip as recorded: (global orientation (T, 3, 3) world, pose (T, P, 3), root position
    (T, 3) world, on the body model's scale)."""
    pose, _ = retarget(clip.rot)
    go = W @ clip.rot["root"] @ C.T
    return go, pose, clip.root_pos @ W.T * retarget.leg_scale


def joint_acceleration_stats(joints: np.ndarray) -> dict:
    """Mean and 95th percentile of the per-joint acceleration magnitude, cm/frame^2, of (T, J, 3)
    joint positions in metres sampled at the video's frame rate."""
    a = np.linalg.norm(joints[2:] - 2 * joints[1:-1] + joints[:-2], axis=-1) * 100.0
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95))}
