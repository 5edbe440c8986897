"""The `jaxvh` command."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

app = typer.Typer(help="jaxvh: 3-D pose tracking from multi-view silhouettes "
                       "with visual hull constraints.", no_args_is_help=True,
                  add_completion=False)


@app.callback()
def main() -> None:
    """jaxvh: 3-D pose tracking from multi-view silhouettes with visual hull constraints."""


@app.command()
def demo(
    out: Path = typer.Option(Path("jaxvh-demo"), help="folder for the figures and results"),
    motion: str = typer.Option("dance_a", help="the motion clip (a DeepMimic name or path)"),
    cameras: int = typer.Option(8, help="8, or 4 for the paper's 4-camera subset"),
    quick: bool = typer.Option(False, help="tiny sizes (a smoke test, as CI runs it)"),
    seed: int = typer.Option(0, help="seed of the subjects and the particle filter"),
) -> None:
    """Render a dance in a skirt, train, track with M1-M5, print errors and fps, save figures."""
    from jaxvh import demo as demo_run

    if cameras not in (4, 8):
        raise typer.BadParameter("--cameras must be 8 or 4")
    sizes = (dict(train_frames=40, test_frames=12, gpdm_steps=40, particles=64) if quick
             else dict(train_frames=300, test_frames=150, gpdm_steps=200, particles=256))
    result = demo_run.run(out, motion=motion, cameras=cameras, seed=seed, **sizes)
    typer.echo(f"\n{result['motion']} in a skirt, {cameras} cameras: trained on "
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
    cameras: int = typer.Option(8, help="8, or 4 for the paper's 4-camera subset"),
    frames: int = typer.Option(300, help="frames at 30 fps"),
    subject: int = typer.Option(0, help="subject index (0 = the training subject)"),
    seed: int = typer.Option(0, help="seed of the subjects' body, clothing and playback"),
    out: Path = typer.Option(Path("sequence.npz"), help="output file (compressed .npz)"),
) -> None:
    """Render a studio sequence: silhouettes, refined volumes, joint angles, to one file."""
    from jaxvh import synth as studio

    if clothing not in ("tight", "loose"):
        raise typer.BadParameter("--clothing must be tight or loose")
    if cameras not in (4, 8):
        raise typer.BadParameter("--cameras must be 8 or 4")
    summary = studio.synth_command(motion, clothing, cameras, frames, subject, seed, out)
    typer.echo(f"{summary['frames']} frames x {summary['cameras']} cameras of "
               f"{summary['motion']} ({summary['clothing']}) in {summary['seconds']:.1f} s "
               f"-> {summary['path']} ({summary['bytes'] / 1e6:.1f} MB)")


@app.command()
def train(
    sequence: Path = typer.Argument(..., help="a training sequence written by `jaxvh synth`"),
    out: Path = typer.Option(Path("model.npz"), help="output model file"),
    latent_dim: int = typer.Option(6, help="dimension d of the GPDM latent space"),
    gpdm_steps: int = typer.Option(200, help="optimiser budget of the GPDM fit"),
) -> None:
    """Learn a motion model (GPDM, RVMs, pose PCA) from a training sequence."""
    from jaxvh import model, synth as studio

    seq = studio.load(sequence)
    m, summary = model.train(seq, model.TrainConfig(latent_dim=latent_dim,
                                                    gpdm_steps=gpdm_steps))
    model.save(m, out)
    rv = summary["relevance_vectors"]
    typer.echo(f"{summary['frames']} frames -> latent dimension {summary['latent_dim']}, "
               f"pose dimensions {summary['pose_dim']}; GPDM objective "
               f"{summary['gpdm_objective']:.1f} after {summary['gpdm_steps']} steps")
    typer.echo("relevance vectors: " + ", ".join(f"{k} {v}" for k, v in rv.items()))
    typer.echo(f"trained in {summary['seconds']:.1f} s -> {out}")


@app.command()
def version() -> None:
    """Print the jaxvh version."""
    from jaxvh import __version__

    typer.echo(__version__)
