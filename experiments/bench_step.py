"""Benchmark: the per-frame tracking step (silhouettes -> joint angles, one jitted call).

Default: a model trained on 300 studio frames of dance_a in a skirt (or `--model`),
a test subject's silhouettes, 8 cameras at 1024x768, 10 mm voxels, 256 particles,
4 orientation candidates per azimuth bin; the same for the 4-camera subset, and for
a batch of sequences stepped together with `jax.vmap`.

The orientation is matched against the training descriptors and the training subject's
hulls seen by each rig (`--orientation-templates training+hull`, as `jaxvh demo` and
`jaxvh table1` do), or the training descriptors alone (`training`).

    python experiments/bench_step.py [--model FILE] [--inverse refined|rvm]
        [--likelihood adaptive|fixed] [--orientation-templates training+hull|training]
        [--mirror-mode on|off] [--direct-mode on|off]
        [--repeats 30] [--batch 4] [--json]
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import table1
from common import median_seconds, report

from jaxvh import carve, evaluate, synth, tracker
from jaxvh import model as jmodel
from jaxvh.cameras import FOUR_OF_EIGHT


def bench_rig(m, rig, grid, frames, height, options, repeats, batch, templates_from):
    """The step's timings on one rig; options are `make_tracker`'s keyword arguments."""
    tr = tracker.make_tracker(m, rig, grid, body_height=height,
                              templates_from=templates_from, **options)
    params = tracker.default_params()
    state = tracker.init(tr, params, jax.random.key(0), frames[0])
    sil = jnp.asarray(frames[1])
    t0 = time.perf_counter()
    jax.block_until_ready(tracker.step_jit(tr, params, state, sil))
    compile_s = time.perf_counter() - t0
    # Steady state over distinct frames, in sequence (as a user's loop runs it).
    sils = [jnp.asarray(f) for f in frames]
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        state, est = tracker.step_jit(tr, params, state, sils[k % len(sils)])
        jax.block_until_ready(est)
        times.append(time.perf_counter() - t0)
    step_ms = 1e3 * float(np.median(times))
    carve_fn = eqx.filter_jit(carve.carve)
    observe_fn = eqx.filter_jit(tracker._observe)
    jax.block_until_ready(carve_fn(tr.plan, sil))
    jax.block_until_ready(observe_fn(tr, sil))
    carve_ms = 1e3 * median_seconds(carve_fn, tr.plan, sil, repeats=repeats)
    observe_ms = 1e3 * median_seconds(observe_fn, tr, sil, repeats=repeats)
    stage_ms = {"carve": carve_ms, "descriptors": observe_ms - carve_ms,
                "orientation_constraint_filter": step_ms - observe_ms}
    out = {"step_ms": step_ms, "fps": 1e3 / step_ms, "compile_s": compile_s,
           "stage_ms": stage_ms}
    if batch > 1:
        keys = jax.random.split(jax.random.key(1), batch)
        states = jax.vmap(lambda k: state._replace(key=k))(keys)
        sil_b = jnp.stack([sils[k % len(sils)] for k in range(batch)])
        vstep = eqx.filter_jit(jax.vmap(tracker.step, in_axes=(None, None, 0, 0)))
        t0 = time.perf_counter()
        jax.block_until_ready(vstep(tr, params, states, sil_b))
        out["batch_compile_s"] = time.perf_counter() - t0
        b_ms = 1e3 * median_seconds(vstep, tr, params, states, sil_b, repeats=max(3, repeats // 3))
        out["batch"] = batch
        out["batch_step_ms"] = b_ms
        out["batch_fps_per_sequence"] = 1e3 / b_ms
        out["batch_fps_total"] = 1e3 * batch / b_ms
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a model file from `jaxvh train` (default: train one)")
    ap.add_argument("--method", default="M5")
    ap.add_argument("--particles", type=int, default=256)
    ap.add_argument("--inverse", default="refined", choices=tracker.INVERSES,
                    help="f^-1 (rvm: the paper's RVM alone)")
    ap.add_argument("--likelihood", default="adaptive", choices=tracker.LIKELIHOODS,
                    help="M4/M5's likelihood width (fixed: the paper's nu)")
    table1.add_tracker_options(ap)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    train_seq = synth.generate("dance_a", "loose", 8, 300, subject=0, seed=0)
    m = jmodel.load(args.model) if args.model else jmodel.train(train_seq)[0]
    hulls = args.orientation_templates == "training+hull"
    test = synth.generate("dance_a", "loose", 8, 16, subject=1, seed=0, progress=False)
    frames = [test.frame_silhouettes(t) for t in range(test.n_frames)]
    h = float(test.subject.height)
    options = dict(method=args.method, n_particles=args.particles, inverse=args.inverse,
                   likelihood=args.likelihood, mirror_mode=args.mirror_mode == "on",
                   direct_mode=args.direct_mode == "on")
    r8 = bench_rig(m, test.rig, test.grid, frames, h, options, args.repeats, args.batch,
                   train_seq if hulls else None)
    four = list(FOUR_OF_EIGHT)
    r4 = bench_rig(m, test.rig.subset(four), test.grid, [f[four] for f in frames], h,
                   options, args.repeats, 1,
                   evaluate.camera_subset(train_seq, four) if hulls else None)
    result = {"device": str(jax.devices()[0]), "method": args.method, "inverse": args.inverse,
              "likelihood": args.likelihood, "orientation_templates": args.orientation_templates,
              "mirror_mode": args.mirror_mode, "direct_mode": args.direct_mode,
              "particles": args.particles, "image": f"{test.rig.width}x{test.rig.height}",
              "grid_voxels": test.grid.n_voxels, "voxel_mm": test.grid.voxel_size * 1e3,
              "fps_8cam": r8["fps"], "fps_4cam": r4["fps"],
              "step_ms_8cam": r8["step_ms"], "step_ms_4cam": r4["step_ms"],
              "compile_s": r8["compile_s"], "compile_s_4cam": r4["compile_s"],
              "stage_ms": r8["stage_ms"], "stage_ms_4cam": r4["stage_ms"],
              **{k: v for k, v in r8.items() if k.startswith("batch")}}
    rows = [("per-frame step, 8 cameras (ms, median)", r8["step_ms"]),
            ("frames per second, 8 cameras", r8["fps"]),
            ("per-frame step, 4 cameras (ms, median)", r4["step_ms"]),
            ("frames per second, 4 cameras", r4["fps"]),
            ("compile, 8 cameras (s)", r8["compile_s"])]
    rows += [(f"  stage {k} (ms)", v) for k, v in r8["stage_ms"].items()]
    if "batch" in r8:
        rows += [(f"vmapped batch of {r8['batch']}: ms per step", r8["batch_step_ms"]),
                 ("  frames per second, all sequences", r8["batch_fps_total"])]
    report(f"bench_step on {result['device']}: {args.method} (f^-1 {args.inverse}, "
           f"likelihood {args.likelihood}, templates {args.orientation_templates}, "
           f"mirror mode {args.mirror_mode}, direct mode {args.direct_mode}), "
           f"{args.particles} particles, "
           f"{result['image']}, {result['grid_voxels']} voxels of {result['voxel_mm']:.0f} mm",
           rows, result, args.json)

if __name__ == "__main__":
    main()
