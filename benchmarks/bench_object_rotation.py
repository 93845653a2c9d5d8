"""The object's rotation through turns (issue: object rotation), on synth-bench: the rotation cues
(texture flow, hand turn) on and off, with the true mesh or a mesh built from frame 0's depth.

Variants, each a full `cari4d run` (fast preset unless --full):

- ``template``: the default, the sequence's object_mesh.ply as the template, both cues on;
- ``template_notexture``: without the texture cue (``selection.flow.enabled = false``);
- ``template_nohand``: without the hand-turn cue (``selection.hand.enabled = false``);
- ``template_nocues``: without both (tracking from the previous pose only, as before them);
- ``rgbd`` and its ``rgbd_no*``: the same on a view of the sequence without object_mesh.ply, so
  that the object's mesh is built from frame 0's depth (``rgbd`` shape) and has its own frame;
- ``rgb``: the template with RGB alone (``--depth body``: depth/ ignored, the person is the ruler).

The default variants share the stages before the object track with ``--seed-runs`` (earlier
runs named SEQ_on, e.g. bench_human_temporal's); each ablation shares its default's. Recorded
per sequence and variant: the rotation error since frame 0 per frame in the camera frame (mean, max, 95th percentile, symmetry-aware: `relative_rotation_error_deg`), the
paper-protocol metrics (CD-o, rot_err_rel first-frame aligned and in the camera frame), the
object track's seconds per frame (wall and CPU), and the flips (`flip_shares`): on the frames the truth has
turned past 90 degrees, how often the estimate is nearer the truth than the truth's half-turned
twins, and how often the result marks the frame ambiguous; and the rest (`bench_object_rest.rest_drift`):
the estimate's largest change over the frames before the true object first moves in the world.

    python benchmarks/bench_object_rotation.py --data DATA/synth-bench --out out/bench_rotation \\
        --seed-runs out/bench_temporal/runs --only 14,15,16
    python benchmarks/bench_object_rotation.py --split synth-flip --data DATA/synth-flip \\
        --out out/bench_flip --only 00,01,02 --variants template,template_notexture

Writes OUT/object_rotation.json (resumes from it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench_object_rest import rest_drift, rest_summary, run_scale
from variant_runs import (metric_means, run_all, run_variant, seeded_split_arguments, sequence_view, split_of,
                          stage_seconds)

_OFF = {"texture": {"flow": {"enabled": False}}, "hand": {"hand": {"enabled": False}},
        "cues": {"flow": {"enabled": False}, "hand": {"enabled": False}}}
VARIANTS = {f"{shape}{'_no' + cue if cue else ''}": {"selection": _OFF[cue]} if cue else {}
            for shape in ("template", "rgbd") for cue in ("", "texture", "hand", "cues")}
VARIANTS["rgb"] = {"depth": {"backend": "body"}}
TURNED_DEG = 90.0  # frames turned farther than this from frame 0 count for the flips


def read_rotations(result: Path, gt: Path) -> dict:
    """The object's rotations (T, 3, 3) of a run's result.npz and of its gt.npz, read once, with what
    the measures need besides: the truth's mesh vertices and symmetry, the result's ambiguous frames."""
    r, g = np.load(result), np.load(gt)
    R_est = np.asarray(r["object_pose"], np.float64)[:, :3, :3]
    return {"R_est": R_est, "R_gt": np.asarray(g["object_pose"], np.float64)[:, :3, :3],
            "vertices": np.asarray(g["object_vertices"], np.float64),
            "sym": str(g["object_symmetry"]) if "object_symmetry" in g.files else "none",
            "ambiguous": r["object_pose_ambiguous"] if "object_pose_ambiguous" in r.files else np.zeros(len(R_est), bool)}


def rotation_errors(R_est: np.ndarray, R_gt: np.ndarray, sym: str) -> dict:
    """Camera-frame rotation error since frame 0 per frame: mean, 95th percentile, max."""
    from cari4d.eval.measures import relative_rotation_error_deg

    err = relative_rotation_error_deg(R_est, R_gt, sym)
    return {"rot_rel_mean_deg": float(err.mean()), "rot_rel_p95_deg": float(np.percentile(err, 95)),
            "rot_rel_max_deg": float(err.max()), "symmetry": sym}


def _half_turn_twins(vertices: np.ndarray, R_gt: np.ndarray, sym: str) -> list[np.ndarray]:
    """(T, 3, 3) tracks of the truth's twins: every frame after the first half turned about one of
    the object's principal axes, frame 0 kept, so that their rotation since frame 0 is the twin's.
    Twins that the declared symmetry makes equal to the truth are left out."""
    from cari4d.eval.measures import relative_rotation_error_deg
    from cari4d.object.flips import half_turns, principal_axes

    twins = []
    for M in half_turns(np.zeros(3), principal_axes(vertices)[1]):
        tw = R_gt @ M[:3, :3]
        tw[0] = R_gt[0]
        if relative_rotation_error_deg(tw, R_gt, sym)[1:].min() > 1.0:
            twins.append(tw)
    return twins


def flip_shares(R_est: np.ndarray, R_gt: np.ndarray, vertices: np.ndarray, sym: str,
                ambiguous: np.ndarray) -> dict:
    """On the frames the truth has turned past `TURNED_DEG` since frame 0 (symmetry-aware): the share
    whose estimate is nearer the truth than every half-turned twin (resolved), the share marked
    ambiguous, and the rotation error since frame 0 there."""
    from cari4d.eval.measures import relative_rotation_error_deg

    turned = relative_rotation_error_deg(np.repeat(R_gt[:1], len(R_gt), 0), R_gt, sym) > TURNED_DEG
    if not turned.any():
        return {"turned_frames": 0}
    err = relative_rotation_error_deg(R_est, R_gt, sym)
    twin_err = np.min([relative_rotation_error_deg(R_est, tw, sym) for tw in _half_turn_twins(vertices, R_gt, sym)],
                      axis=0)
    return {"turned_frames": int(turned.sum()), "resolved": float((err < twin_err)[turned].mean()),
            "ambiguous": float(np.asarray(ambiguous, bool)[turned].mean()),
            "rot_rel_mean_deg_turned": float(err[turned].mean())}


def row_of(seq: Path, work: Path, seeds: Path | None, variant: str, fast: bool) -> dict:
    out = work / "runs" / f"{seq.name}_{variant}"
    shape, _, ablation = variant.partition("_")
    src = seq if shape in ("template", "rgb") else sequence_view(seq, work / "input" / seq.name,
                                                                   lambda name: not name.startswith("object_mesh"))
    if ablation:
        seed = work / "runs" / f"{seq.name}_{shape}"
    else:
        seed = seeds / f"{seq.name}_on" if seeds is not None and shape == "template" else None
    info = run_variant(src, out, VARIANTS[variant], seed, fast)
    frames = int(info["frames"])
    rot = read_rotations(out / "result.npz", seq / "gt" / "gt.npz")
    return {"means": info["metrics"]["summary"], "camera_frame": info["metrics"].get("camera_frame"),
            "frames": frames, "rotation": rotation_errors(rot["R_est"], rot["R_gt"], rot["sym"]),
            "flips": flip_shares(rot["R_est"], rot["R_gt"], rot["vertices"], rot["sym"], rot["ambiguous"]),
            "rest": rest_drift(out / "result.npz", seq / "gt" / "gt.npz", run_scale(info, seq / "gt" / "gt.npz")),
            "object_track_seconds_per_frame": float(stage_seconds(info)["object_track"]) / frames,
            "object_track_cpu_seconds_per_frame": float(stage_seconds(info, cpu=True)["object_track"]) / frames}


def summarise(rows: dict) -> dict:
    out = {}
    for v in VARIANTS:
        got = [r[v] for r in rows.values() if v in r]
        if not got:
            continue
        s = {"sequences": len(got)}
        for key in ("rot_rel_mean_deg", "rot_rel_p95_deg", "rot_rel_max_deg"):
            s[key] = float(np.mean([g["rotation"][key] for g in got]))
        flips = [g["flips"] for g in got if g.get("flips", {}).get("turned_frames")]
        if flips:  # pooled over the turned frames of every sequence
            n = np.array([f["turned_frames"] for f in flips], float)
            s["flips"] = {k: float(np.average([f[k] for f in flips], weights=n)) for k in ("resolved", "ambiguous")}
        s["rest"] = rest_summary([g["rest"] for g in got if "rest" in g])
        s.update(metric_means(got, ("cd_o", "rot_err_rel")))
        out[v] = s
    return out


def main() -> None:
    ap = seeded_split_arguments(__doc__.split("\n")[0], "out/bench_rotation", ",".join(VARIANTS))
    args = ap.parse_args()
    seqs = split_of(args)

    def show(name, variant, row):
        print(name, variant, {k: round(v, 2) if isinstance(v, float) else v for k, v in row["rotation"].items()},
              {k: round(float(row["means"][k]), 2) for k in ("cd_o", "rot_err_rel") if k in row["means"]},
              {k: round(v, 2) for k, v in row["flips"].items()},
              {k: round(v, 2) for k, v in row["rest"].items() if isinstance(v, float)},
              f"{row['object_track_seconds_per_frame']:.2f} s/frame", flush=True)

    run_all("object_rotation", seqs, args.variants.split(","), args.out / "object_rotation.json",
            set(filter(None, args.redo.split(","))), lambda seq, v: row_of(seq, args.out, args.seed_runs, v, not args.full),
            summarise, {"preset": "default" if args.full else "fast", "variants": VARIANTS}, show)


if __name__ == "__main__":
    main()
