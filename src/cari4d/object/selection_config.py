"""The settings of the object's hypothesis selection (`cari4d.object.selection`; docs/method.md §2)."""

from __future__ import annotations

from dataclasses import dataclass, field

from cari4d.object.flips import FlipConfig
from cari4d.object.flow import FlowConfig
from cari4d.object.hand_cue import HandCueConfig


@dataclass
class SelectionConfig:
    iou_threshold: float = 0.5  # delta_m
    jump_iou_threshold: float = 0.5  # forward-jump target (demo: 0.3)
    jump_visibility: float = 0.7
    rot_base_deg: float = 13.0  # delta_R = rot_base + elapsed frames x angular velocity
    angular_velocity_deg: float = 2.5  # per frame at 30 fps (demo: 0.1)
    reliable_visibility: float = 0.7  # demo: 0.5
    reliable_recent_frames: int = 15  # demo: 30
    reregister_attempts: int = 5
    relaxed_iou_min: float = 0.08
    jump_frames: int = 30  # S
    # Ours: after a jump, the backward tracking goes on into the frames before the gap while it
    # disagrees with them by more than this and explains them as well (`object.mend`); 0: off.
    mend_min_deg: float = 20.0
    pool_rgb_only: bool = True  # pool RGB-only registrations with the RGB-D ones
    pool_cluster_deg: float = 10.0
    pool_cluster_dist: float = 0.1
    include_tracked: bool = False  # also offer the pose tracked from the previous frame (not in the paper)
    backward_filter: bool = True
    iou_max_side: int = 160  # masks are compared at this resolution (longer side, px)
    # Not in the paper: unreliable frames where the object is (almost) hidden get the pose
    # interpolated between the reliable frames around them (slerp + linear), instead of whatever the
    # tracker held without seeing anything.
    interpolate_hidden: bool = True
    hidden_visibility: float = 0.1
    # Speed (not in the paper, which registers every frame: ``register_every_frame=True``). By default a
    # frame whose previous frame is reliable is first tracked from that pose (the generator's cheap
    # ``track``: previous pose + perturbations); its candidates go through the same IoU + temporal
    # filters, with IoU >= ``track_iou_threshold`` (stricter than delta_m, so a drifting track falls
    # back early). Only when none passes does the frame get the paper's full registration. Every
    # ``register_interval`` frames (0: never) registration runs anyway as a safety net.
    register_every_frame: bool = False
    track_iou_threshold: float = 0.6
    # Ours: a tracked candidate outside the rotation gate but within the gate of this many frames
    # passes when it explains the mask better by gate_escape_iou than every gated one; without
    # depth the track counts as lost there instead (the frame is registered). 0: off.
    gate_escape_iou: float = 0.1
    gate_escape_frames: int = 7
    # Depth gate (ours): with depth, a candidate whose rendered depth differs from the observed depth
    # by more than this fraction (median over the pixels where both see the object, the human's
    # excluded) gets IoU 0. Mask IoU alone accepted a box 2.4x too far away on a 300-frame sequence,
    # and RGB-only candidates, placed by their silhouette, sit off the depth by the scale search's
    # error (-7 % on the demo: 21 cm at 2.8 m). The mesh scale and the RGB-D candidates are fitted to
    # this same depth map, so its global error cancels; what is left is its local warp (<= 3 % in
    # the synthetic estimate) and edge blur, which the median ignores. 0 disables.
    depth_gate_rel: float = 0.05
    register_interval: int = 30
    # Rest hold (ours, issue "Object rotation"): while the image of the object is unchanged since
    # the frame where it was last seen moving (its mask, where no person covers it in either frame,
    # overlaps that frame's with IoU >= rest_mask_iou, and its colour differs by at most
    # rest_rgb_diff levels on average), the pose of that frame is kept. Tracking re-ran the ICP on
    # every frame's noisy depth and let a resting box wander by 16-18 mm (synth-bench 00, 05).
    # No tracked candidate may explain the frame better by rest_iou_margin (then the whole rest run
    # takes it), and a rest does not start on a frame whose pose turned by more than rest_start_deg
    # since the frame before. rest_mask_iou = 0 disables it.
    rest_mask_iou: float = 0.95
    rest_rgb_diff: float = 8.0
    rest_iou_margin: float = 0.01  # the held pose's IoU may fall this far below a tracked pose's
    rest_start_deg: float = 2.0
    rest_min_pixels: int = 50  # fewer unoccluded object pixels than this: no judgement, track instead
    # under a moving camera both images are blurred by this before their colours are compared: the
    # depth's few-percent error misplaces a fine texture by a pixel after a few cm of camera travel
    rest_motion_blur_px: float = 1.5
    # ... and their masks compared with this tolerance (`rest.tolerant_iou`): sub-pixel image motion
    rest_motion_tolerance_px: int = 1
    # Texture flow (ours, issue "Object rotation"): tracking starts from the previous pose moved by
    # the object's feature tracks (`cari4d.object.flow`), then from the previous pose if that fails.
    flow: FlowConfig = field(default_factory=FlowConfig)
    # ... and where the flow has no prediction, from the previous pose turned with the hand that
    # holds the object (its palm landmarks' rotation, `cari4d.object.hand_cue`).
    hand: HandCueConfig = field(default_factory=HandCueConfig)
    # Flips (ours): each frame's half-turned twins judged by silhouette and texture (`object.flips`).
    flips: FlipConfig = field(default_factory=FlipConfig)
