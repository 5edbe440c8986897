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
    cameras: int = typer.Option(8, help="8, or 4 for the paper's 4-camera subset"),
    quick: bool = typer.Option(False, help="small images and a coarse grid (for CI)"),
    repeats: int = typer.Option(20, help="timed repetitions of the per-frame front end"),
) -> None:
    """Run the geometric front end on an analytic body in a skirt and write figures.

    Until the tracking stage lands, the demo renders a body-sized analytic scene
    with the studio rig, carves its visual hull, computes its descriptor, prints
    the phantom-volume ratio and the per-frame time, and saves figures to OUT.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from jaxvh import analytic, carve, descriptor, figures
    from jaxvh import cameras as cams

    if cameras not in (4, 8):
        raise typer.BadParameter("--cameras must be 8 or 4")
    out.mkdir(parents=True, exist_ok=True)
    steps = tqdm(total=5, desc="demo", unit="step")
    rig = (cams.studio_rig(8, width=256, height=192, focal_px=190.0) if quick
           else cams.studio_rig(8))
    if cameras == 4:
        rig = rig.subset(cams.FOUR_OF_EIGHT)
    grid = carve.studio_grid(voxel_size=0.025 if quick else 0.01)
    body_height = 1.7
    scene = analytic.body_scene(skirt=True, height=body_height)
    steps.set_postfix_str("rendering silhouettes")
    sil = analytic.silhouettes(rig, scene)
    steps.update()

    steps.set_postfix_str("compiling")
    p = carve.plan(rig, grid)
    front_end = jax.jit(lambda pl, s: descriptor.hull_descriptors(
        pl, s, body_height, jnp.zeros(1)))
    t0 = time.perf_counter()
    desc, hull, axis = jax.block_until_ready(front_end(p, jnp.asarray(sil)))
    compile_s = time.perf_counter() - t0
    carve.check_overflow(p, hull)
    steps.update()

    steps.set_postfix_str("timing")
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(front_end(p, jnp.asarray(sil)))
        times.append(time.perf_counter() - t0)
    ms = 1e3 * float(np.median(times))
    steps.update()

    steps.set_postfix_str("refined volume")
    hull_dense = np.asarray(carve.to_dense(p, hull))
    refined = analytic.inside(grid.centres(), scene)
    steps.update()

    steps.set_postfix_str("figures")
    figures.silhouettes(sil, out / "silhouettes.png")
    figures.hull_vs_refined(grid, refined, hull_dense, out / "hull_vs_refined.png",
                            np.asarray(axis))
    figures.descriptor_bars(np.asarray(desc[0]), out / "descriptor.png")
    steps.update()
    steps.close()

    contained = float((hull_dense & refined).sum() / max(refined.sum(), 1))
    result = {
        "cameras": rig.n_cameras, "image": f"{rig.width}x{rig.height}",
        "voxel_mm": grid.voxel_size * 1e3, "grid_voxels": grid.n_voxels,
        "hull_voxels": int(hull_dense.sum()), "refined_voxels": int(refined.sum()),
        "phantom_ratio": float(hull_dense.sum() / max(refined.sum(), 1)),
        "refined_inside_hull": contained,
        "reference_axis_m": [float(a) for a in axis],
        "front_end_ms": ms, "compile_s": compile_s,
    }
    (out / "result.json").write_text(json.dumps(result, indent=1))
    typer.echo(f"{rig.n_cameras} cameras at {rig.width}x{rig.height}, "
               f"{grid.n_voxels} voxels of {grid.voxel_size * 1e3:.0f} mm")
    typer.echo(f"visual hull / refined volume: {result['phantom_ratio']:.2f} "
               f"(refined voxels inside the hull: {100 * contained:.1f} %)")
    typer.echo(f"front end (carve + surface + descriptor): {ms:.1f} ms per frame "
               f"({1e3 / ms:.0f} fps), compile {compile_s:.1f} s")
    typer.echo(f"figures and result.json in {out}/")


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
