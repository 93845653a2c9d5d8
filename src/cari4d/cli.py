"""The `cari4d` command. Each subcommand imports its heavy modules only when it runs."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import List, Optional

import typer

from cari4d.core.errors import Cari4dError
from cari4d.run.registry import NAMES as STAGE_NAMES

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Reconstruct 4D human-object interaction from video (CARI4D).")


def _print_version(value: bool) -> None:
    if value:
        from cari4d import __version__

        typer.echo(f"cari4d {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="print the version and exit"),
          verbose: bool = typer.Option(False, "--verbose", "-v",
                                       help="also show the native libraries' console output (mediapipe, "
                                            "TensorFlow Lite, warp), hidden by default")) -> None:
    """Reconstruct 4D human-object interaction from video (CARI4D)."""
    from cari4d.core.console import set_verbose

    if verbose:
        set_verbose(True)
    else:
        # mediapipe's C++ logging (glog/absl) that does go through its log levels; the rest is
        # written straight to fd 2 and silenced around those calls (cari4d.core.console).
        os.environ.setdefault("GLOG_minloglevel", "2")
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


PRESETS = "default, fast, smoke"
_PRESET_HELP = f"named configuration: {PRESETS} (docs/pipeline.md)"
_SET_HELP = ("SECTION.KEY=VALUE: one config field, after --config (repeatable; the value is JSON when it "
             "parses, else a string), e.g. --set joint_opt.n_steps=500")
_BODY_HELP = "body model: anny (the default, installed) or smplh (your SMPL-H files, docs/body.md)"


def _user_errors(fn):
    """Print user-facing errors as one line instead of a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Cari4dError as err:
            typer.secho(f"error: {err}", fg="red", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.secho("interrupted; finished stages are cached, rerun the same command to resume.",
                        fg="yellow", err=True)
            raise typer.Exit(130) from None

    return wrapper


def _entry(module: str, attr: str, command: str):
    """The function implementing a subcommand; a plain message if this version does not have it."""
    import importlib

    try:
        return getattr(importlib.import_module(module), attr)
    except ModuleNotFoundError as exc:
        if exc.name and (module == exc.name or module.startswith(exc.name + ".")) and exc.name.startswith("cari4d"):
            typer.secho(f"`cari4d {command}` is not available in this version yet ({module} is missing).",
                        fg="yellow", err=True)
            raise typer.Exit(2) from None
        raise


# Unknown --SECTION.KEY options reach the command as ctx.args: the flags generated from the typed
# config (cari4d.run.config_flags), resolved and checked there.
_CONFIG_FLAGS = {"allow_extra_args": True, "ignore_unknown_options": True}
_FLAGS_EPILOG = ("Every setting is also a flag generated from the typed configuration: --SECTION.KEY VALUE, "
                 "e.g. --joint-opt.n-steps 500 or --no-temporal.enabled (`cari4d config flags` lists them).")


@app.command(context_settings=_CONFIG_FLAGS, epilog=_FLAGS_EPILOG)
@_user_errors
def run(
    ctx: typer.Context,
    seq: Path = typer.Argument(..., help="a video file (mp4, mov, avi, mkv, webm) or a sequence folder "
                                         "(rgb.mp4 or rgb/, optional camera.json, depth/, masks/)"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (result.npz, cache/, run.json, ...)"),
    depth: Optional[str] = typer.Option(None, help="metric depth: auto (the default: sensor when SEQ/depth/ "
                                                   "exists, else body), sensor (SEQ/depth/), body (the person "
                                                   "as the ruler), unidepth"),
    fov: Optional[float] = typer.Option(None, help="horizontal field of view in degrees (without camera.json)"),
    fx: Optional[float] = typer.Option(None, help="focal length in pixels of the video (without camera.json)"),
    max_size: Optional[int] = typer.Option(None, "--max-size", help="long side of the working frames in pixels "
                                                                    "(default 960; 0: native)"),
    object_mask: Optional[Path] = typer.Option(None, "--object-mask", help="PNG of the object's mask in frame 0"),
    object_box: Optional[str] = typer.Option(None, "--object-box", help="X0,Y0,X1,Y1: a box around the object "
                                                                        "in frame --object-frame (video pixels)"),
    object_point: Optional[str] = typer.Option(None, "--object-point", help="X,Y: a point on the object in frame "
                                                                            "--object-frame (video pixels)"),
    object_frame: Optional[int] = typer.Option(None, "--object-frame", help="the frame --object-box/--object-point "
                                                                            "mark (default 0)"),
    object_mesh: Optional[Path] = typer.Option(None, "--object-mesh", help="the object's mesh (obj, ply, glb), "
                                                                          "metric or normalised"),
    shape: Optional[str] = typer.Option(None, help="object shape without --object-mesh: rgbd (needs depth), "
                                                   "silhouette (the default without depth), hunyuan3d"),
    from_stage: Optional[str] = typer.Option(None, "--from", help="rerun from this stage on: " + ", ".join(STAGE_NAMES)),
    body_model: Optional[str] = typer.Option(None, "--body-model", help=_BODY_HELP),
    preset: Optional[str] = typer.Option(None, "--preset", help=_PRESET_HELP + "; default: default"),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON file overriding config fields"),
    settings: Optional[List[str]] = typer.Option(None, "--set", help=_SET_HELP),
    device: str = typer.Option("cpu", help="torch device: cpu or cuda"),
    fast: bool = typer.Option(False, help="fewer optimisation steps (for quick looks): --preset fast"),
    outputs: bool = typer.Option(True, help="write overlay video, scene.glb, report.html"),
    rrd_depth: bool = typer.Option(False, "--rrd-depth", help="recording.rrd also holds each frame's depth map "
                                                              "(several times larger)"),
) -> None:
    """Reconstruct one sequence."""
    run_cli = _entry("cari4d.apps.run", "run_cli", "run")
    run_cli(seq, out, from_stage=from_stage, config_path=config, device=device, fast=fast, outputs=outputs,
            preset=preset, settings=settings or (), config_flags=ctx.args, depth=depth, fov=fov, fx=fx, max_size=max_size,
            object_mask=object_mask, object_mesh=object_mesh, object_box=object_box, object_point=object_point,
            object_frame=object_frame, shape=shape, rrd_depth=rrd_depth, body_model=body_model)


@app.command(context_settings=_CONFIG_FLAGS, epilog=_FLAGS_EPILOG)
@_user_errors
def demo(
    ctx: typer.Context,
    out: Path = typer.Option(Path("out/demo"), "--out", "-o", help="output folder"),
    frames: int = typer.Option(120, help="length of the synthetic demo sequence (a whole interaction in 4 s at 30 fps; fewer frames play it faster than a person moves)"),
    seed: int = typer.Option(0, help="seed of the synthetic sequence"),
    preset: str = typer.Option("fast", "--preset", help=_PRESET_HELP),
    settings: Optional[List[str]] = typer.Option(None, "--set", help=_SET_HELP.replace(", after --config", "")),
    body_model: Optional[str] = typer.Option(None, "--body-model", help=_BODY_HELP),
) -> None:
    """Generate a short synthetic sequence, reconstruct it, and print metrics against its ground truth."""
    run_demo = _entry("cari4d.apps.demo", "run_demo", "demo")
    run_demo(out, frames=frames, seed=seed, preset=preset, settings=settings or (), body_model=body_model,
             config_flags=ctx.args)


config_app = typer.Typer(no_args_is_help=True, help="The configuration a run uses.")
app.add_typer(config_app, name="config")


@config_app.command("show", context_settings=_CONFIG_FLAGS, epilog=_FLAGS_EPILOG)
@_user_errors
def config_show(
    ctx: typer.Context,
    preset: Optional[str] = typer.Option(None, "--preset", help=_PRESET_HELP + "; default: default"),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON file overriding config fields"),
    settings: Optional[List[str]] = typer.Option(None, "--set", help=_SET_HELP),
) -> None:
    """Print the effective configuration (preset, then --config, then --set and the generated flags) as
    JSON, without running."""
    show_config_cli = _entry("cari4d.apps.config_show", "show_config_cli", "config show")
    show_config_cli(preset, config_path=config, settings=settings or (), config_flags=ctx.args)


@config_app.command("flags")
@_user_errors
def config_flags(
    preset: Optional[str] = typer.Option(None, "--preset", help=_PRESET_HELP + "; default: default"),
) -> None:
    """List every setting as the flag `cari4d run` takes for it, with its type and the preset's value."""
    list_flags_cli = _entry("cari4d.apps.config_show", "list_flags_cli", "config flags")
    list_flags_cli(preset)


@app.command()
@_user_errors
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="output folder (a sequence, or a split's parent folder)"),
    frames: int = typer.Option(150, help="frames per sequence"),
    seed: int = typer.Option(0, help="random seed"),
    family: Optional[str] = typer.Option(None, help="object family (default: chosen by the seed)"),
    interaction: Optional[str] = typer.Option(None, help="interaction script (default: chosen by the seed)"),
    width: int = typer.Option(640), height: int = typer.Option(480),
    depth: str = typer.Option("estimate", help="what goes to depth/: 'estimate' (simulated monocular) or 'true'"),
    imperfect_masks: bool = typer.Option(False, help="noisy mask boundaries and missed frames"),
    split: Optional[str] = typer.Option(None, help="generate a whole named split, e.g. synth-bench"),
) -> None:
    """Write synthetic human-object interaction sequences with ground truth."""
    generate_sequence = _entry("cari4d.synth", "generate_sequence", "synth")
    generate_split = _entry("cari4d.synth", "generate_split", "synth")
    if split:
        generate_split(split, out)
    else:
        generate_sequence(out, frames=frames, seed=seed, family=family, interaction=interaction,
                          width=width, height=height, depth=depth, imperfect_masks=imperfect_masks)


@app.command(name="eval")
@_user_errors
def eval_cmd(
    pred: Path = typer.Argument(..., help="result.npz, or the output folder holding it"),
    gt: Path = typer.Argument(..., help="ground truth gt.npz"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="JSON file for the metrics"),
    per_frame: bool = typer.Option(False, help="include per-frame values in the JSON"),
) -> None:
    """Evaluate a result against ground truth (CD-h/o/c, Acc-h/o, contact, ...)."""
    run_eval_cli = _entry("cari4d.eval.report", "run_eval_cli", "eval")
    run_eval_cli(pred, gt, out=out, per_frame=per_frame)


@app.command()
@_user_errors
def benchmark(
    split: str = typer.Argument("synth-bench", help="a named split or a folder of sequences"),
    out: Path = typer.Option(Path("out/benchmark"), "--out", "-o"),
    stages: str = typer.Option("full", help="ablation: init | refine | full | all"),
    limit: Optional[int] = typer.Option(None, help="only the first N sequences"),
    only: Optional[str] = typer.Option(None, help="comma-separated sequence names or numbers, e.g. 00,02,09"),
    preset: Optional[str] = typer.Option(None, "--preset", help=_PRESET_HELP + "; default: default"),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON file overriding config fields"),
    settings: Optional[List[str]] = typer.Option(None, "--set", help=_SET_HELP),
    fast: bool = typer.Option(False, "--fast", help="the demo's reduced optimisation steps: --preset fast"),
    depth: Optional[str] = typer.Option(None, help="depth source for every sequence (e.g. body: ignore depth/); "
                                                   "default auto"),
) -> None:
    """Run the pipeline on every sequence of a split and tabulate every metric.

    Each run's configuration: --preset, --config, --set, then the ablation's settings and --depth."""
    run_benchmark_cli = _entry("cari4d.apps.benchmark", "run_benchmark_cli", "benchmark")
    run_benchmark_cli(split, out, stages=stages, limit=limit, fast=fast, only=only, depth=depth, preset=preset,
                      config=config, settings=settings or ())


@app.command()
@_user_errors
def view(result: Path = typer.Argument(..., help="an output folder or its result.npz")) -> None:
    """Open the rerun recording of a result (needs the `viz` extra)."""
    view_cli = _entry("cari4d.viz.rerun_log", "view_cli", "view")
    view_cli(result)


@app.command()
@_user_errors
def export(
    result: Path = typer.Argument(..., help="an output folder or its result.npz"),
    out: Path = typer.Option(..., "--out", "-o"),
    format: str = typer.Option("ply", help="ply | glb | smpl"),
) -> None:
    """Export a result to per-frame PLY, an animated GLB, or SMPL-style parameters."""
    export_cli = _entry("cari4d.apps.export", "export_cli", "export")
    export_cli(result, out, format)


@app.command()
@_user_errors
def batch(
    inputs: List[str] = typer.Argument(..., help="sequence folders, globs or a manifest file"),
    out: Path = typer.Option(..., "--out", "-o"),
    engine: str = typer.Option("ray", help="ray | local"),
    address: Optional[str] = typer.Option(None, help="Ray cluster address (default: start a local one)"),
    workers: int = typer.Option(2, help="parallel sequences on a local cluster"),
    retries: int = typer.Option(1, help="retries per failed sequence"),
    num_cpus: float = typer.Option(1.0, help="CPUs per sequence"),
    num_gpus: float = typer.Option(0.0, help="GPUs per sequence"),
    memory_gb: Optional[float] = typer.Option(None, help="memory per sequence (Ray scheduling)"),
    preset: Optional[str] = typer.Option(None, "--preset", help=_PRESET_HELP + "; default: default"),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON file overriding config fields"),
    settings: Optional[List[str]] = typer.Option(None, "--set", help=_SET_HELP),
    fast: bool = typer.Option(False, help="fewer optimisation steps: --preset fast"),
    device: str = typer.Option("cpu", help="torch device: cpu or cuda"),
    outputs: bool = typer.Option(True, help="write overlay video, scene.glb, report.html per sequence"),
) -> None:
    """Reconstruct many sequences on Ray (or sequentially with --engine local).

    Each sequence's configuration: --preset, --config, --set, then its manifest line's overrides."""
    run_batch_cli = _entry("cari4d.apps.batch", "run_batch_cli", "batch")
    run_batch_cli(inputs, out, engine=engine, address=address, workers=workers, retries=retries,
                  num_cpus=num_cpus, num_gpus=num_gpus, memory_gb=memory_gb, config=config, fast=fast,
                  device=device, outputs=outputs, preset=preset, settings=settings or ())


@app.command()
@_user_errors
def train(
    out: Path = typer.Option(Path("out/coconet"), "--out", "-o"),
    data: Optional[Path] = typer.Option(None, help="folder of synthetic sequences (default: generate)"),
    steps: Optional[int] = typer.Option(None, help="training steps (default: TrainConfig's, 1200: the shipped model)"),
    resume: bool = typer.Option(True),
    init: str = typer.Option("real", help="initial poses: real (the pipeline's stages, shipped), perturbed (GT) or mix"),
    normalise_targets: Optional[bool] = typer.Option(None, "--normalise-targets/--no-normalise-targets",
                                                     help="divide each pose loss by its target's mean size "
                                                          "(default: TrainConfig's, on: the shipped model)"),
) -> None:
    """Train the CoCoNet refinement and contact network on synthetic data."""
    train_cli = _entry("cari4d.apps.train", "train_cli", "train")
    train_cli(out, data=data, steps=steps, resume=resume, init=init, normalise_targets=normalise_targets)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Warnings for people running the command: the sentence, not the library file and source line."""
    return f"warning: {message}\n"


def main() -> None:
    import warnings

    warnings.formatwarning = _one_line_warning
    app(prog_name="cari4d")


if __name__ == "__main__":
    sys.exit(main())
