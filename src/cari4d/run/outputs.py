"""The end of a run: the metrics against the sequence's ground truth, when it has one, and the
visual outputs (object.obj, scene.glb, overlay.mp4, recording.rrd, report.html)."""

from __future__ import annotations

from cari4d.core.types import HOITrack
from cari4d.run.frames import object_mask_at

MASK_SOURCES = {"sequence": "the sequence's own masks", "mask": "the given mask, followed through the video",
                "box": "the --object-box prompt, followed through the video",
                "point": "the --object-point prompt, followed through the video",
                "proposal": "the automatic proposal, followed through the video"}


def evaluate_if_gt(ctx, track: HOITrack) -> dict | None:
    """Metrics against SEQ/gt/gt.npz when it exists (written into run.json and the report)."""
    gt_path = ctx.reader.ground_truth_path()
    return None if gt_path is None else metrics_against(track, gt_path, ctx.cfg.eval)


def metrics_against(track: HOITrack, gt_path, cfg) -> dict:
    """run.json's ``metrics``: the evaluation's means as ``summary`` beside its ``camera_frame``
    figures (the paper's first-frame alignment moves the whole scene by the frame-0 human's error,
    so an object placed well in the camera can score badly), units and info."""
    from cari4d.eval.metrics import evaluate
    from cari4d.io.results import load_result

    d = evaluate(track, load_result(gt_path), cfg).to_dict(per_frame=False)
    return {"summary": d.pop("means"), **d}


def _scale_extras(ctx) -> dict:
    """The report's scale curve and the scale it chose (object_metric's with sensor depth), or why none."""
    sc, om = ctx.outputs["scale"], ctx.outputs["object_metric"]
    if len(sc.curve):
        return {"scale_curve": sc.curve, "scale": sc.scale}
    if sc.searched:
        why = "no evaluated scale had a finite score"
    elif not sc.provisional:
        why = "not searched: the object mesh is metric"
    else:
        why = f"not searched: from the {sc.info.get('anchor', 'body')} anchor and the hands"
    return {"scale_curve": [], "scale": om.scale, "scale_note": f"{why}; scale {om.scale:.4g}"}


def frame_sinks(out, camera, cfg, total: int) -> list:
    """The per-frame outputs of a run folder: overlay.mp4 (keeping the report's stills of its
    ``total`` frames) and, when rerun-sdk is installed, recording.rrd (else recording.rrd.txt says
    why there is none)."""
    from cari4d.core.errors import BackendUnavailable
    from cari4d.viz.overlay import OverlaySink
    from cari4d.viz.report import still_positions

    sinks = [OverlaySink(out / "overlay.mp4", camera, cfg.overlay_stride, keep=still_positions(total))]
    try:
        from cari4d.viz.rerun_log import RerunSink

        sinks.append(RerunSink(out / "recording.rrd", camera, camera.fps, depth=cfg.rrd_depth))
    except BackendUnavailable as exc:
        (out / "recording.rrd.txt").write_text(f"{exc}\n")
    return sinks


def write_frame_outputs(chunks, reader, out, camera, cfg, progress) -> dict:
    """overlay.mp4 and recording.rrd of a track given whole or in pieces, in one pass over the input
    frames; ``progress(done, total)``. Returns the overlay's stills for the report."""
    from cari4d.viz.frame_pass import draw_frames

    total = -(-len(reader) // max(1, cfg.overlay_stride))
    sinks = frame_sinks(out, camera, cfg, total)
    draw_frames(chunks, reader, sinks, cfg.overlay_stride, lambda d: progress(d, total))
    return sinks[0].stills


def write_outputs(ctx, track: HOITrack, run_info: dict, metrics: dict | None, videos: bool = True) -> None:
    """object.obj, scene.glb, report.html and, with ``videos`` (a long video's windows leave them to
    the whole video's), overlay.mp4 and recording.rrd."""
    from cari4d.core.files import atomic_writer
    from cari4d.viz.glb import write_animated_glb
    from cari4d.viz.report import write_report

    out = ctx.out
    obj = ctx.outputs["object_metric"].mesh
    with atomic_writer(out / "object.obj") as f:  # a full disk must not leave half a mesh
        obj.to_trimesh().export(f, file_type="obj")
    write_animated_glb(track, out / "scene.glb", fps=ctx.camera.fps, camera=ctx.camera)
    stills = write_frame_outputs([track], ctx.reader, out, ctx.camera, ctx.cfg, ctx.progress) if videos else None
    extra = {**_scale_extras(ctx), "selection_jumps": ctx.outputs["object_track"].jumps,
             "loss_log": ctx.outputs["joint_opt"].loss_log, "overlay_video": out / "overlay.mp4" if videos else None,
             "overlay_stills": stills}
    masks = ctx.outputs["object_masks"]
    start = object_mask_at(ctx, masks.frame)
    if start is not None:
        why = masks.info.get("why", "")
        extra["object_mask"] = (ctx.reader.rgb(masks.frame), start, f"frame {masks.frame}, from "
                                f"{MASK_SOURCES[masks.source]}{f' ({why})' if why else ''}")
    gt_path = ctx.reader.ground_truth_path()
    if gt_path is not None:
        from cari4d.io.results import load_result

        extra["gt_contacts"] = load_result(gt_path).contacts
    write_report(out, track, run_info, metrics, extra)
