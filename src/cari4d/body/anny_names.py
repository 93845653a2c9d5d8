"""The names of the anny backend: which anny bones are optimised, its shape parameters, the
surface keypoints appended to its joints, its body parts and its mediapipe landmark counterparts.
"""

from __future__ import annotations

# The bones of ``body_pose``, in order (21, as many as SMPL's body joints).
BODY_POSE_BONES: tuple[str, ...] = (
    "spine05", "spine03", "spine01", "neck01", "head",
    "clavicle.L", "shoulder01.L", "upperarm01.L", "lowerarm01.L", "wrist.L",
    "clavicle.R", "shoulder01.R", "upperarm01.R", "lowerarm01.R", "wrist.R",
    "upperleg01.L", "lowerleg01.L", "foot.L",
    "upperleg01.R", "lowerleg01.R", "foot.R",
)

# The bones of ``hand_pose`` per hand (suffix .L / .R added): 5 fingers x 3 phalanges, thumb first.
HAND_POSE_BONES: tuple[str, ...] = tuple(f"finger{f}-{k}" for f in range(1, 6) for k in range(1, 4))

# Shape = anny phenotype parameters, each in [0, 1] (clamped outside), 0.5 = anny's default body.
SHAPE_NAMES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")

# Surface keypoints appended after the bone heads in ``joint_names`` (".L"/".R" = the body's left/right).
SIDED_KEYPOINTS = ("eye_inner", "eye", "eye_outer", "ear", "mouth", "heel", "foot_index",
                    "fingertip1", "fingertip2", "fingertip3", "fingertip4", "fingertip5", "palm")
KEYPOINT_NAMES: tuple[str, ...] = ("kp_nose",) + tuple(
    f"kp_{n}.{s}" for s in ("L", "R") for n in SIDED_KEYPOINTS)

# Bone-name prefixes of each part; a bone belongs to the first matching prefix.
PART_PREFIXES = (
    ("head", ("neck", "head", "eye")),
    ("torso", ("root", "pelvis", "spine", "clavicle", "shoulder")),
    ("upperarm", ("upperarm",)), ("forearm", ("lowerarm",)),
    ("hand", ("wrist", "metacarpal", "finger")),
    ("thigh", ("upperleg",)), ("shin", ("lowerleg",)), ("foot", ("foot", "toe")),
)

# Each mediapipe landmark's anny joint (``{s}``: the side suffix L / R).
MP_POSE_TO_ANNY = {
    "nose": "kp_nose",
    **{f"{side}_{n}": f"kp_{k}.{s}" for side, s in (("left", "L"), ("right", "R")) for n, k in (
        ("eye_inner", "eye_inner"), ("eye", "eye"), ("eye_outer", "eye_outer"), ("ear", "ear"),
        ("heel", "heel"), ("foot_index", "foot_index"))},
    "mouth_left": "kp_mouth.L", "mouth_right": "kp_mouth.R",
    # BlazePose: pinky and index = first knuckle (MCP), thumb = second knuckle (IP).
    **{f"{side}_{n}": f"{b}.{s}" for side, s in (("left", "L"), ("right", "R")) for n, b in (
        ("shoulder", "upperarm01"), ("elbow", "lowerarm01"), ("wrist", "wrist"), ("pinky", "finger5-1"),
        ("index", "finger2-1"), ("thumb", "finger1-3"), ("hip", "upperleg01"), ("knee", "lowerleg01"),
        ("ankle", "foot"))},
}

MP_HAND_TO_ANNY = {
    "wrist": "wrist.{s}",
    "thumb_cmc": "finger1-1.{s}", "thumb_mcp": "finger1-2.{s}", "thumb_ip": "finger1-3.{s}",
    "thumb_tip": "kp_fingertip1.{s}",
    **{f"{name}_{j}": f"finger{f}-{k}.{{s}}" for f, name in ((2, "index"), (3, "middle"), (4, "ring"),
                                                            (5, "pinky"))
       for k, j in ((1, "mcp"), (2, "pip"), (3, "dip"))},
    **{f"{name}_tip": f"kp_fingertip{f}.{{s}}" for f, name in ((2, "index"), (3, "middle"), (4, "ring"),
                                                             (5, "pinky"))},
}
