"""Training-stage benchmark: GPDM fit and multivariate RVM fit against their peers.

    python experiments/bench_train.py            # table
    python experiments/bench_train.py --json     # table, then one JSON line
    python experiments/bench_train.py --rvm-seeds 0-31 --json   # RVM vs fastrvm per seed

Data: a smooth 6-D latent trajectory (a looping motion: sums of sinusoids) pushed
through a random two-layer tanh map into D = 160 "descriptors" with noise; a second
trajectory (other phase and speed) is held out. GPDM: N = 300, d = 6, 200 optimiser
steps; peer GPy GPLVM (RBF, Q = 6, optimize(max_iters=200)). RVM: descriptors (300 x
160) -> true latent (6); peers fastrvm RVR and sklearn-rvm EMRVR, one model per
output, same RBF width. Compile and steady-state times are reported separately
(steady = the fastest of --repeat calls after the first, and of more until they have
taken 0.5 s, each timed after block_until_ready; the machine may be shared, the minimum
is the least disturbed).
Our fits run with one BLAS thread (see gpdm.fit); GPy and fastrvm are timed both with
their default BLAS threads and with one, and the faster counts. Peers that are not
installed (the `bench` extra) are skipped with a note. `--rvm-seeds A-B` runs only the
RVM against fastrvm, on the data of each seed in A..B, and reports the ratios.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import threadpoolctl
from tqdm.auto import tqdm

from jaxvh import gpdm, rvm


def trajectory(n, phase, speed, rng_map, rng_noise, D=160, d=6, noise=0.02):
    """Latent Z (n, d) of a looping motion and its descriptors V (n, D)."""
    t = phase + speed * np.arange(n) * 2 * np.pi / 100.0
    freqs = np.array([1, 1, 2, 2, 3, 3])[:d]
    shifts = np.linspace(0, np.pi, d)
    Z = np.sin(freqs * t[:, None] + shifts) * np.array([1.0, 0.9, 0.6, 0.5, 0.3, 0.25])[:d]
    A = rng_map.normal(size=(d, 64)) * 1.5
    b = rng_map.normal(size=64)
    C = rng_map.normal(size=(64, D)) / 8
    V = np.tanh(Z @ A + b) @ C + noise * rng_noise.normal(size=(n, D))
    return Z, V


def data(seed=0):
    """Training (Z, V) and held-out (Z, V) from the same map."""
    train = trajectory(300, 0.0, 1.0, np.random.default_rng(seed), np.random.default_rng(seed + 1))
    test = trajectory(200, 0.7, 1.13, np.random.default_rng(seed), np.random.default_rng(seed + 2))
    return train, test


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kw))
    return out, time.perf_counter() - t0


def best_of(repeat, fn, *args, **kw):
    """(result, fastest wall time) of at least `repeat` calls, and of more while they
    have taken less than 0.5 s in all (at most 50): the least disturbed by other load,
    and fits of a few ms get as many tries as each other."""
    runs = [timed(fn, *args, **kw) for _ in range(repeat)]
    while sum(t for _, t in runs) < 0.5 and len(runs) < 50:
        runs.append(timed(fn, *args, **kw))
    return runs[-1][0], min(t for _, t in runs)


def peer_at_best(repeat, fn):
    """A peer timed with its default BLAS threads and with one (as our fits run, see
    gpdm.fit): (result, fastest, default-threads time, one-thread time)."""
    result, default_s = best_of(repeat, fn)
    with threadpoolctl.threadpool_limits(limits=1, user_api="blas"):
        _, one_thread_s = best_of(repeat, fn)
    return result, min(default_s, one_thread_s), default_s, one_thread_s


def bench_gpdm(V, steps, repeat):
    (model, info), first = timed(gpdm.fit, V, 6, max_steps=steps, progress=False)
    (model, info), steady = best_of(repeat, gpdm.fit, V, 6, max_steps=steps, progress=False)
    Vr = jax.vmap(lambda x: gpdm.mu_V(model, x))(model.X)
    rel = float(jnp.linalg.norm(Vr - V) / np.linalg.norm(V - V.mean(0)))
    return {"gpdm_fit_s": steady, "gpdm_compile_s": first - steady,
            "gpdm_final_objective": info.objective,
            "gpdm_initial_objective": info.initial_objective,
            "gpdm_steps": info.steps, "gpdm_accepted_steps": info.accepted_steps,
            "gpdm_grad_norm": info.grad_norm, "gpdm_recon_rel_err": rel}, model


def bench_inverse_map(model, V, Vt):
    """f^-1 = RVM descriptor -> GPDM latent: error on the training frames (relative to
    the latent spread) and, for held-out frames, the distance to the nearest
    training latent point (relative to the mean step of the training trajectory)."""
    X = np.asarray(model.X)
    inv, _ = rvm.fit(V, X)
    f_inv = jax.vmap(lambda v: rvm.predict(inv, v)[0])
    Xr = np.asarray(f_inv(jnp.asarray(V, jnp.float32)))
    Xh = np.asarray(f_inv(jnp.asarray(Vt, jnp.float32)))
    step = np.linalg.norm(np.diff(X, axis=0), axis=1).mean()
    near = np.sqrt(((Xh[:, None] - X[None]) ** 2).sum(-1)).min(1)
    return {"finv_train_rel_err": float(np.linalg.norm(Xr - X) / np.linalg.norm(X - X.mean(0))),
            "finv_heldout_dist_in_steps": float(near.mean() / step)}


def bench_gpy(V, steps, repeat):
    if importlib.util.find_spec("GPy") is None:
        return {"gpy_gplvm_fit_s": None}, "GPy not installed: GPLVM skipped"
    import GPy

    def run():
        m = GPy.models.GPLVM(V - V.mean(0), 6, kernel=GPy.kern.RBF(6))
        m.optimize(max_iters=steps)
        return m

    m, fit_s, default_s, one_thread_s = peer_at_best(repeat, run)
    return {"gpy_gplvm_fit_s": fit_s,
            "gpy_gplvm_fit_default_threads_s": default_s,
            "gpy_gplvm_fit_one_blas_thread_s": one_thread_s,
            "gpy_gplvm_final_objective": float(m.objective_function())}, None


def bench_rvm(V, Z, Vt, Zt, repeat):
    (model, info), first = timed(rvm.fit, V, Z)
    (model, info), steady = best_of(repeat, rvm.fit, V, Z)
    predict = jax.jit(jax.vmap(lambda x: rvm.predict(model, x)))
    q = jnp.asarray(Vt[:256] if len(Vt) >= 256 else np.resize(Vt, (256, Vt.shape[1])), jnp.float32)
    jax.block_until_ready(predict(q))
    reps = 200
    t0 = time.perf_counter()
    for _ in range(reps):
        out = predict(q)
    jax.block_until_ready(out)
    pred_s = (time.perf_counter() - t0) / reps
    mean_of = jax.vmap(lambda x: rvm.predict(model, x)[0])
    mean = np.asarray(mean_of(jnp.asarray(Vt, jnp.float32)))
    train_mean = np.asarray(mean_of(jnp.asarray(V, jnp.float32)))
    return {"rvm_fit_s": steady, "rvm_compile_s": first - steady,
            "rvm_relevance_vectors": info.relevance_vectors, "rvm_iterations": info.iterations,
            "rvm_converged": info.converged, "rvm_full": info.full, "rvm_predict_256_s": pred_s,
            "rvm_heldout_rmse": float(np.sqrt(np.mean((mean - Zt) ** 2))),
            "rvm_train_rmse": float(np.sqrt(np.mean((train_mean - Z) ** 2)))}, \
        float(model.lengthscale)


def bench_peer(name, module, make, V, Z, Vt, Zt, repeat):
    if importlib.util.find_spec(module) is None:
        return {f"{name}_fit_s": None}, f"{module} not installed: skipped"

    def run():
        models = []
        for m in range(Z.shape[1]):
            est = make()
            est.fit(V, Z[:, m])                   # EMRVR.fit does not return the estimator
            models.append(est)
        return models

    if repeat > 1:
        models, fit_s, default_s, one_thread_s = peer_at_best(repeat, run)
        times = {f"{name}_fit_default_threads_s": default_s,
                 f"{name}_fit_one_blas_thread_s": one_thread_s}
    else:                                   # EMRVR: minutes per run, default threads only
        (models, fit_s), times = best_of(1, run), {}
    pred = np.stack([est.predict(Vt) for est in models], 1)
    n_rv = [len(getattr(est, "relevance_", getattr(est, "relevance_vectors_", [])))
            for est in models]
    return {f"{name}_fit_s": fit_s, **times,
            f"{name}_heldout_rmse": float(np.sqrt(np.mean((pred - Zt) ** 2))),
            f"{name}_relevance_vectors": n_rv}, None


def fastrvm_maker(lengthscale):
    """fastrvm's RVR with the same RBF width as ours and a bias."""
    gamma = 1.0 / (2 * lengthscale**2)
    return lambda: __import__("fastrvm").RVR(kernel="rbf", gamma=gamma, fit_intercept=True)


def rvm_seeds(seeds, repeat, as_json):
    """RVM against fastrvm on the data of each seed: fit times, ratio, held-out errors."""
    rows = []
    for seed in tqdm(seeds, desc="seeds"):
        (Z, V), (Zt, Vt) = data(seed)
        ours, ls = bench_rvm(V, Z, Vt, Zt, repeat)
        peer, note = bench_peer("fastrvm", "fastrvm", fastrvm_maker(ls), V, Z, Vt, Zt, repeat)
        if note:
            raise SystemExit(note)
        rows.append({"seed": seed, "rvm_fit_s": ours["rvm_fit_s"],
                     "fastrvm_fit_s": peer["fastrvm_fit_s"],
                     "speedup": peer["fastrvm_fit_s"] / ours["rvm_fit_s"],
                     "rvm_iterations": ours["rvm_iterations"],
                     "rvm_heldout_rmse": ours["rvm_heldout_rmse"],
                     "fastrvm_heldout_rmse": peer["fastrvm_heldout_rmse"]})
    print(f"{'seed':>4} {'RVM s':>8} {'fastrvm s':>10} {'speed-up':>9} {'iterations':>10} "
          f"{'held-out RMSE ours / fastrvm':>29}")
    for r in rows:
        print(f"{r['seed']:>4} {r['rvm_fit_s']:>8.4f} {r['fastrvm_fit_s']:>10.4f} "
              f"{r['speedup']:>8.2f}x {r['rvm_iterations']:>10} "
              f"{r['rvm_heldout_rmse']:>14.5f} / {r['fastrvm_heldout_rmse']:.5f}")
    worst = min(rows, key=lambda r: r["speedup"])
    print(f"smallest speed-up {worst['speedup']:.2f}x (seed {worst['seed']})")
    if as_json:
        print(json.dumps({"device": str(jax.devices()[0]), "rows": rows,
                          "min_speedup": worst["speedup"], "min_speedup_seed": worst["seed"]}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--steps", type=int, default=200, help="optimiser budget (GPDM and GPLVM)")
    ap.add_argument("--peers", default="gpy,fastrvm,sklearn_rvm",
                    help="comma-separated peers to run (sklearn_rvm's EMRVR takes minutes)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="steady-state timings are the fastest of at least this many runs "
                         "(EMRVR runs once)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    ap.add_argument("--rvm-seeds", default=None, metavar="A-B",
                    help="only the RVM against fastrvm, on the data of seeds A..B")
    args = ap.parse_args()
    if args.rvm_seeds:
        first, _, last = args.rvm_seeds.partition("-")
        if not (first.isdigit() and (last or first).isdigit() and int(last or first) >= int(first)):
            raise SystemExit(f"--rvm-seeds wants A-B with 0 <= A <= B, got {args.rvm_seeds!r}")
        return rvm_seeds(range(int(first), int(last or first) + 1), args.repeat, args.json)
    run_peers = set(args.peers.split(",")) if args.peers else set()
    (Z, V), (Zt, Vt) = data(args.seed)
    res, notes = {"device": str(jax.devices()[0]), "seed": args.seed, "N": V.shape[0],
                  "D": V.shape[1], "d": 6}, []
    r, model = bench_gpdm(V, args.steps, args.repeat)
    res.update(r)
    r, note = (bench_gpy(V, args.steps, args.repeat) if "gpy" in run_peers
               else ({}, "GPy GPLVM not requested"))
    res.update(r)
    notes += [note] if note else []
    r, ls = bench_rvm(V, Z, Vt, Zt, args.repeat)       # first: its compile time is its own
    res.update(r)
    res.update(bench_inverse_map(model, V, Vt))
    peers = [
        ("fastrvm", "fastrvm", fastrvm_maker(ls)),
        ("sklearn_rvm", "sklearn_rvm",
         lambda: __import__("sklearn_rvm").EMRVR(kernel="rbf", gamma=1.0 / (2 * ls**2))),
    ]
    for name, module, make in peers:
        if name not in run_peers:
            notes.append(f"{name} not requested")
            continue
        repeat = 1 if name == "sklearn_rvm" else args.repeat
        r, note = bench_peer(name, module, make, V, Z, Vt, Zt, repeat)
        res.update(r)
        notes += [note] if note else []

    def fmt(v):
        return "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)

    rows = [
        ("GPDM fit (steady, s)", "gpdm_fit_s"), ("GPDM compile (s)", "gpdm_compile_s"),
        ("GPDM objective: initial", "gpdm_initial_objective"),
        ("GPDM objective: final", "gpdm_final_objective"), ("GPDM steps / accepted", None),
        ("GPDM final grad max-norm", "gpdm_grad_norm"),
        ("GPDM mu_V relative error (train)", "gpdm_recon_rel_err"),
        ("f^-1 relative error (train)", "finv_train_rel_err"),
        ("f^-1 held-out: dist to trajectory/step", "finv_heldout_dist_in_steps"),
        ("GPy GPLVM fit (s), the faster of", "gpy_gplvm_fit_s"),
        ("  default BLAS threads", "gpy_gplvm_fit_default_threads_s"),
        ("  one BLAS thread", "gpy_gplvm_fit_one_blas_thread_s"),
        ("RVM fit (steady, s)", "rvm_fit_s"), ("RVM compile (s)", "rvm_compile_s"),
        ("RVM relevance vectors", "rvm_relevance_vectors"),
        ("RVM slots all used (capacity hit)", "rvm_full"), ("RVM iterations", "rvm_iterations"),
        ("RVM predict 256 queries (s)", "rvm_predict_256_s"),
        ("RVM held-out RMSE", "rvm_heldout_rmse"), ("RVM train RMSE", "rvm_train_rmse"),
        ("fastrvm 6 fits (s), the faster of", "fastrvm_fit_s"),
        ("  default BLAS threads", "fastrvm_fit_default_threads_s"),
        ("  one BLAS thread", "fastrvm_fit_one_blas_thread_s"), ("fastrvm held-out RMSE", "fastrvm_heldout_rmse"),
        ("fastrvm relevance vectors", "fastrvm_relevance_vectors"),
        ("sklearn-rvm EMRVR 6 fits (s)", "sklearn_rvm_fit_s"),
        ("sklearn-rvm held-out RMSE", "sklearn_rvm_heldout_rmse"),
        ("sklearn-rvm relevance vectors", "sklearn_rvm_relevance_vectors"),
    ]
    print(f"device: {res['device']}; N = {res['N']}, D = {res['D']}, d = 6, budget {args.steps}")
    for label, key in rows:
        value = (f"{res['gpdm_steps']} / {res['gpdm_accepted_steps']}" if key is None
                 else fmt(res.get(key)))
        print(f"  {label:<36} {value}")
    if res.get("gpy_gplvm_fit_s"):
        speedup = res["gpy_gplvm_fit_s"] / res["gpdm_fit_s"]
        print(f"  {'GPDM speed-up over GPy GPLVM':<36} {speedup:.2f}x")
    if res.get("fastrvm_fit_s"):
        speedup = res["fastrvm_fit_s"] / res["rvm_fit_s"]
        print(f"  {'RVM speed-up over fastrvm':<36} {speedup:.2f}x")
    for note in notes:
        print("  note:", note)
    if args.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
