"""The `jaxvh` command."""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(help="jaxvh: 3-D pose tracking from multi-view silhouettes "
                       "with visual hull constraints.", no_args_is_help=True,
                  add_completion=False)


def _checked_motion(motion: str) -> str:
    """motion, once the clip loader accepts it (a usage error naming the shipped clips if not)."""
    from jaxvh.synth import mocap

    try:
        mocap.load_clip(motion)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--motion") from None
    return motion


def _count(n: int, noun: str) -> str:
    """'1 camera', '8 cameras'."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


@app.callback()
def main() -> None:
    """jaxvh: 3-D pose tracking from multi-view silhouettes with visual hull constraints."""


@app.command()
def demo(
    out: Path = typer.Option(Path("jaxvh-demo"), help="folder for the figures and results"),
    motion: str = typer.Option("dance_a", help="the motion clip (a DeepMimic name or path)"),
    cameras: int = typer.Option(8, min=1, help="studio cameras on the ring (8; 4: the paper's "
                                               "subset)"),
    quick: bool = typer.Option(False, help="tiny sizes (a smoke test, as CI runs it)"),
    seed: int = typer.Option(0, help="seed of the subjects and the particle filter"),
) -> None:
    """Render a dance in a skirt, train, track with M1-M5, print errors and fps, save figures."""
    from jaxvh import demo as demo_run

    _checked_motion(motion)
    sizes = (dict(train_frames=40, test_frames=12, gpdm_steps=40, particles=64) if quick
             else dict(train_frames=300, test_frames=150, gpdm_steps=200, particles=256))
    result = demo_run.run(out, motion=motion, cameras=cameras, seed=seed, **sizes)
    typer.echo(f"\n{result['motion']} in a skirt, {_count(cameras, 'camera')}: trained on "
               f"{result['train_frames']} frames of subject 0 in "
               f"{result['training']['seconds']:.0f} s, tracked {result['test_frames']} "
               f"frames of subject 1")
    typer.echo(f"{'method':<8}{'RMS deg':>9}{'geodesic':>10}{'heading':>9}{'fps':>7}"
               f"{'compile s':>11}")
    for method, r in result["methods"].items():
        typer.echo(f"{method:<8}{r['rms_deg']:>9.2f}{r['geodesic_deg']:>10.2f}"
                   f"{r['heading_error_deg']:>9.1f}{r['fps']:>7.1f}{r['compile_s']:>11.1f}")
    typer.echo(f"figures, model and result.json in {out}/")


@app.command()
def synth(
    motion: str = typer.Option("dance_a", help="a DeepMimic clip name (e.g. dance_a, walk, "
                                              "jump) or the path of a clip file"),
    clothing: str = typer.Option("loose", help="tight or loose (a skirt)"),
    cameras: int = typer.Option(8, min=1, help="studio cameras on the ring (8; 4: the paper's "
                                               "subset)"),
    frames: int = typer.Option(300, min=1, help="frames at 30 fps"),
    subject: int = typer.Option(0, min=0, help="subject index (0 = the training subject)"),
    seed: int = typer.Option(0, help="seed of the subjects' body, clothing and playback"),
    out: Path = typer.Option(Path("sequence.npz"), help="output file (compressed .npz)"),
) -> None:
    """Render a studio sequence: silhouettes, refined volumes, joint angles, to one file."""
    from jaxvh import synth as studio

    if clothing not in ("tight", "loose"):
        raise typer.BadParameter("--clothing must be tight or loose")
    _checked_motion(motion)
    summary = studio.synth_command(motion, clothing, cameras, frames, subject, seed, out)
    typer.echo(f"{_count(summary['frames'], 'frame')} x "
               f"{_count(summary['cameras'], 'camera')} of "
               f"{summary['motion']} ({summary['clothing']}) in {summary['seconds']:.1f} s "
               f"-> {summary['path']} ({summary['bytes'] / 1e6:.1f} MB)")


@app.command()
def train(
    sequence: Path = typer.Argument(..., exists=True, dir_okay=False,
                                   help="a training sequence written by `jaxvh synth`"),
    out: Path = typer.Option(Path("model.npz"), help="output model file"),
    latent_dim: int = typer.Option(6, min=1, help="dimension d of the GPDM latent space"),
    gpdm_steps: int = typer.Option(200, min=1, help="optimiser budget of the GPDM fit"),
    dynamics_order: str = typer.Option("auto", help="the GPDM's dynamics on the last 1 (the "
                                                    "paper's) or 2 latent points, or auto: "
                                                    "the better fit of the two"),
) -> None:
    """Learn a motion model (GPDM, RVMs, pose PCA) from a training sequence."""
    from jaxvh import model
    from jaxvh import synth as studio

    try:
        order = model.dynamics_order(dynamics_order)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--dynamics-order") from None
    seq = studio.load(sequence)
    m, summary = model.train(seq, model.TrainConfig(latent_dim=latent_dim,
                                                    gpdm_steps=gpdm_steps,
                                                    dynamics_order=order))
    model.save(m, out)
    rv = summary["relevance_vectors"]
    typer.echo(f"{summary['frames']} frames -> latent dimension {summary['latent_dim']} "
               f"(dynamics of order {summary['dynamics_order']}), "
               f"pose dimensions {summary['pose_dim']}; GPDM objective "
               f"{summary['gpdm_objective']:.1f} after {summary['gpdm_steps']} steps")
    typer.echo("relevance vectors: " + ", ".join(f"{k} {v}" for k, v in rv.items()))
    if summary["rvm_full"]:
        typer.echo(f"filled all {m.config.rvm_capacity} slots (TrainConfig.rvm_capacity): "
                   + ", ".join(summary["rvm_full"]))
    if summary["rvm_singular"]:
        typer.echo("stopped where the posterior became singular (the targets leave no "
                   "noise to fit): " + ", ".join(summary["rvm_singular"]))
    typer.echo(f"trained in {summary['seconds']:.1f} s -> {out}")


@app.command()
def track(
    sequence: Path = typer.Argument(..., exists=True, dir_okay=False,
                                   help="a sequence written by `jaxvh synth`"),
    model_file: Path = typer.Option(..., "--model", exists=True, dir_okay=False,
                                    help="a model written by `jaxvh train`"),
    method: str = typer.Option("M5", help="M1 ... M5 (see README)"),
    cameras: int = typer.Option(0, min=0, help="track with N evenly spaced cameras of the sequence's "
                                        "(4 of 8: the paper's subset; 0: all of them)"),
    particles: int = typer.Option(256, min=1, help="particles (M4, M5)"),
    inverse: str = typer.Option("refined", help="f^-1: refined (the RVM refined on the GPDM's "
                                               "map) or rvm (the paper's)"),
    likelihood: str = typer.Option("adaptive", help="likelihood width of M4/M5: adaptive (set "
                                                    "per frame from f^-1's least-squares "
                                                    "variance) or fixed (the paper's nu)"),
    body_height: float = typer.Option(0.0, min=0.0, help="subject height m (0: estimate it "
                                                         "from the visual hulls of the first "
                                                         "frames)"),
    max_gap: int | None = typer.Option(None, min=0, help="empty frames in a row the dynamics "
                                                         "bridge before the track is lost and "
                                                         "re-seeded (default: the tracker's)"),
    seed: int = typer.Option(0, help="seed of the particle filter"),
    params: str = typer.Option("", help="tracker parameter overrides, e.g. "
                                        "process_noise=0.2,nu=0.07 (fast motions: see README)"),
    templates_from: Path | None = typer.Option(
        None, exists=True, dir_okay=False,
        help="the training sequence (`jaxvh synth`, the same rig): the orientation also "
             "matches its hulls at their true headings (README, Orientation templates)"),
    mirror_mode: bool = typer.Option(
        True, help="M4/M5: a second likelihood mode at the mirror image of f^-1 "
                   "(README, Mirror mode)"),
    direct_mode: bool = typer.Option(
        True, help="M4/M5: a likelihood mode at the direct detection (README, Direct mode)"),
    start: str = typer.Option("rvm", help="M4/M5: refine f^-1 from the inverse RVM's "
                                          "prediction (rvm) or from the direct detection's "
                                          "training pose (direct; README, Start of f^-1)"),
    out: Path = typer.Option(Path("track.npz"), help="output: per-frame results (.npz)"),
) -> None:
    """Track a sequence: per-frame joint angles and orientation (and errors vs ground truth)."""
    import jax
    import numpy as np

    from jaxvh import evaluate, model, tracker
    from jaxvh import synth as studio
    from jaxvh.cameras import evenly_spaced

    try:
        tracker_params, _ = tracker.parse_params(params)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--params") from None
    seq = studio.load(sequence)
    template_seq = studio.load(templates_from) if templates_from else None
    if cameras:
        try:
            seq = evaluate.camera_subset(seq, evenly_spaced(seq.rig.n_cameras, cameras))
            if template_seq is not None:
                template_seq = evaluate.camera_subset(
                    template_seq, evenly_spaced(template_seq.rig.n_cameras, cameras))
        except ValueError as err:
            raise typer.BadParameter(str(err), param_hint="--cameras") from None
    m = model.load(model_file)
    # At most 30 frames spread over the sequence size the carving lists; the first 10
    # give the body height when it is not given.
    spread = np.unique(np.linspace(0, seq.n_frames - 1, min(30, seq.n_frames)).astype(int))
    try:
        tr = tracker.make_tracker(m, seq.rig, seq.grid, method=method, n_particles=particles,
                                  inverse=inverse, likelihood=likelihood,
                                  max_gap=tracker.MAX_GAP if max_gap is None else max_gap,
                                  sample_silhouettes=(seq.frame_silhouettes(t) for t in spread),
                                  templates_from=template_seq, mirror_mode=mirror_mode,
                                  direct_mode=direct_mode, start=start)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    if body_height <= 0:
        first = [seq.frame_silhouettes(t) for t in range(min(10, seq.n_frames))]
        body_height = tracker.estimate_body_height(tr, first)
        typer.echo(f"estimated body height {body_height:.3f} m from the visual hull")
    tr = tracker.with_body_height(tr, body_height)
    r = evaluate.run_sequence(tr, tracker_params, jax.random.key(seed), seq)
    np.savez_compressed(out, joint_names=np.array(m.joint_names),
                        **{k: np.asarray(v) for k, v in r.items()})
    fps = 1.0 / np.median(r["step_s"][1:]) if len(r["step_s"]) > 1 else float("nan")
    typer.echo(f"{method}: {seq.n_frames} frames at {fps:.1f} fps -> {out}")
    if "rms_deg" in r:
        typer.echo(f"RMS joint-angle error {evaluate.rms_deg(r['joint_angles'], seq.joint_angles):.2f}"
                   f" deg, geodesic {np.mean(r['geodesic_deg']):.2f} deg, median heading error "
                   f"{np.median(r['heading_error_deg']):.1f} deg")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True,
                                "help_option_names": []})
def table1(ctx: typer.Context) -> None:
    """The paper's Table 1 on the studio (runs experiments/table1.py; its --help lists the
    options: --clips, --subjects, --frames, --seed, --out, --methods, --cameras, ...)."""
    import importlib.util

    import jaxvh

    script = Path(jaxvh.__file__).resolve().parent.parent / "experiments" / "table1.py"
    if not script.is_file():
        raise typer.BadParameter(f"{script} is missing: `jaxvh table1` runs from a clone of "
                                 "the repository (pip install -e .)")
    spec = importlib.util.spec_from_file_location("jaxvh_table1", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(list(ctx.args))


@app.command()
def version() -> None:
    """Print the jaxvh version."""
    from jaxvh import __version__

    typer.echo(__version__)
