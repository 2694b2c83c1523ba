"""Benchmark: the pairwise (TDOA) solver on the four real UTIL UWB flights.

Per flight: batch, iSAM2, and mapping with anchors A4..A7 unknown (batch), each
from the range differences alone and again with the downward laser range
(``+tof``: ``height_file = "tof.csv"``, its offset estimated; the default "auto" does
the same on an imported flight, the plain cases set ``height_file = ""``). Scored on the
flight part (true tag height > 0.3 m); the solver sees only the anchors and the
measurements. Prints RMSE, median, 95th percentile, anchor error and solve time.

    python experiments/bench/util.py [--quick] [--factors] [--data DIR]

Targets (issue 7): tag RMSE <= 0.20 m on every flight (aim 0.15 m); with 4
anchors unknown, anchor error <= 0.3 m and tag RMSE <= 0.25 m.

The full run ends with a bound on the mapping (``--no-bound`` skips it): the *true* tag
track fixed, anchors A4..A7 fitted to the range differences by the solver's robust loss,
started at their surveyed positions -- jointly, and each alone with the other seven at
their surveyed positions. It reads the truth on purpose: it says how close to the survey
any anchor map from these measurements can come, and is not a result of the solver.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from fgslam.backend.pairwise import PairwiseConfig, solve_pairwise
from fgslam.tools.dataset import load_dataset
from fgslam.tools.results import compute_metrics
from fgslam.tools.results import scoring_mask
from fgslam.tools.util_import import TOF_FILE, import_util

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "util-uwb-tdoa"
FLIGHTS = ("0425-traj1", "0425-traj2", "0425-traj13", "0425-traj14")
UNKNOWN = (4, 5, 6, 7)


def run_case(ds, solver: str, cfg: PairwiseConfig) -> dict:
    """Solve one flight and score it (flight part): rmse, median, p95, worst mapped anchor, solve time."""
    est = solve_pairwise(ds, cfg, solver=solver)
    met = compute_metrics(ds, est, scoring_mask(ds, est.t_s))
    row = {"rmse": met["trajectory"]["rmse_m"], "median": met["trajectory"]["median_m"],
           "p95": met["trajectory"]["p95_m"], "time": est.info["solve_time_s"], "anchor": float("nan")}
    mapped = [s.id for s in ds.speakers if s.position is None]
    if mapped:
        row["anchor"] = max(met["speakers"][s] for s in mapped)
    if "online_position_m" in est.info:
        online = np.asarray(est.info["online_position_m"])
        t_online = np.asarray(est.info["online_t_s"])
        on = compute_metrics(ds, type(est)(t_s=t_online, position_m=online), scoring_mask(ds, t_online))
        row["online_rmse"] = on["trajectory"]["rmse_m"]
    return row


def factor_timing(ds, cfg: PairwiseConfig) -> None:
    """Time one Gauss-Newton iteration (linearize + eliminate + error) of three factor designs.

    Same flight, same knots, known anchors, no robust loss:
    ``stacked``: one CustomFactor per knot interval (the solver's design, WNOA interpolation);
    ``per-measurement``: the same maths, one CustomFactor per measurement;
    ``range-pair``: two C++ ``RangeFactorWithTransformBias3D`` per measurement on Pose3 knots (nearest
    knot, no interpolation) sharing one nuisance bias variable: ``|x - s_a| + b = 0``, ``|x - s_b| + b = m``.
    """
    import gtsam
    from gtsam.symbol_shorthand import B, L, X

    from fgslam.backend import pairwise as pw
    from fgslam.backend.tdoa_factor import IntervalMeasurements, interval_factor

    prob = pw._problem(ds, cfg)
    n = len(prob.knot_t_s) - 1
    values = pw._initial_values(ds, prob, cfg, 0, n, pw._start_position(ds, prob, cfg))
    none = np.zeros(len(ds.speakers), bool)

    def timed(graph, vals, label, n_factors):
        graph.error(vals)
        t0 = time.perf_counter()
        reps = 3
        for _ in range(reps):
            lin = graph.linearize(vals)
            t1 = time.perf_counter()
            lin.eliminateMultifrontal()
            t2 = time.perf_counter()
            graph.error(vals)
        total = (time.perf_counter() - t0) / reps
        print(f"{label:<16} {n_factors:>7} factors  {1e3 * total:8.1f} ms per iteration "
              f"(eliminate {1e3 * (t2 - t1):.1f} ms)", flush=True)

    # stacked
    graph = gtsam.NonlinearFactorGraph()
    for k in range(n):
        graph.add(pw._motion_factor(prob, k, np.full(3, cfg.accel_psd_m2ps3)))
    base = graph.size()
    for block in prob.intervals(0, n):
        graph.add(interval_factor(block, prob.anchors_m, none, "none", 1.0))
    graph.push_back(pw._first_state_priors(ds, cfg))
    timed(graph, values, "stacked", graph.size() - base)
    # per-measurement CustomFactor
    graph = gtsam.NonlinearFactorGraph()
    for k in range(n):
        graph.add(pw._motion_factor(prob, k, np.full(3, cfg.accel_psd_m2ps3)))
    for block in prob.intervals(0, n):
        for i in range(len(block.m)):
            one = IntervalMeasurements(block.k, block.coef[i:i + 1], block.a[i:i + 1], block.b[i:i + 1],
                                       block.m[i:i + 1], block.inv_sigma[i:i + 1], block.bias[i:i + 1],
                                       block.bias_sign[i:i + 1])
            graph.add(interval_factor(one, prob.anchors_m, none, "none", 1.0))
    graph.push_back(pw._first_state_priors(ds, cfg))
    timed(graph, values, "per-measurement", graph.size() - base)
    # two RangeFactorWithTransformBias3D per measurement, Pose3 knots, nuisance bias per measurement
    graph = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    pos, _ = pw._knot_states(values, n + 1, 3)
    for k in range(n + 1):
        vals.insert(X(k), gtsam.Pose3(gtsam.Rot3(), pos[k]))
    for k in range(n):
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(),
                                           gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(), pos[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    for j, s in enumerate(prob.anchors_m):
        vals.insert(L(j), s)
        graph.add(gtsam.PriorFactorPoint3(L(j), s, gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    noise = gtsam.noiseModel.Isotropic.Sigma(1, cfg.sigma_m / np.sqrt(2))
    knot = np.clip(np.rint((prob.t_s - prob.knot_t_s[0]) / prob.dt_s).astype(int), 0, n)
    eye = gtsam.Pose3()
    for i in range(len(prob.m)):
        k, a, b = int(knot[i]), int(prob.a[i]), int(prob.b[i])
        da = np.linalg.norm(pos[k] - prob.anchors_m[a])
        db = np.linalg.norm(pos[k] - prob.anchors_m[b])
        vals.insert(B(i), float((prob.m[i] - da - db) / 2))
        graph.add(gtsam.RangeFactorWithTransformBias3D(X(k), L(a), B(i), 0.0, noise, eye))
        graph.add(gtsam.RangeFactorWithTransformBias3D(X(k), L(b), B(i), float(prob.m[i]), noise, eye))
    timed(graph, vals, "range-pair (C++)", 2 * len(prob.m))


def anchor_bound(ds, cfg: PairwiseConfig) -> dict:
    """The anchor map these range differences prefer when the tag track is known exactly (the truth).

    The measurements touching a position-less anchor, on the scored (flight) part, with the
    tag at its true position interpolated to each measurement; the other anchors at their
    surveyed positions. Cauchy loss at the solver's threshold (``sigma_m * loss_scale``).

    Returns
    -------
    dict
        ``ids`` (U,) the mapped anchors; ``joint_m`` (U,) their distances to the survey, m, fitted
        together; ``alone_m`` (U,) each fitted alone; ``cost_survey``, ``cost_fit``: the robust cost
        of the joint fit's measurements at the surveyed and at the fitted positions.
    """
    ids = [s.id for s in ds.speakers]
    unknown = [i for i, s in enumerate(ds.speakers) if s.position is None]
    survey = np.array([ds.truth.speakers[i] for i in ids], dtype=float)
    td, gt = ds.tdoa, ds.truth.trajectory
    mask = scoring_mask(ds, td.t_s)
    use = np.isin(td.speaker_a, unknown) | np.isin(td.speaker_b, unknown)
    use &= True if mask is None else mask
    a, b, m = td.speaker_a[use], td.speaker_b[use], td.range_diff_m[use]
    tag = np.stack([np.interp(td.t_s[use], gt.t_s, gt.position_m[:, k]) for k in range(3)], axis=1)
    scale = cfg.sigma_m * cfg.loss_scale

    def residual(x: np.ndarray, which: list[int]) -> np.ndarray:
        an = survey.copy()
        an[which] = x.reshape(-1, 3)
        return np.linalg.norm(tag - an[b], axis=1) - np.linalg.norm(tag - an[a], axis=1) - m

    def fit(which: list[int]) -> np.ndarray:
        sol = least_squares(residual, survey[which].ravel(), args=(which,), loss="cauchy", f_scale=scale)
        return sol.x.reshape(-1, 3)

    def cost(r: np.ndarray) -> float:  # scipy's Cauchy rho, summed
        return float(0.5 * scale ** 2 * np.sum(np.log1p((r / scale) ** 2)))

    joint = fit(unknown)
    return {"ids": [ids[i] for i in unknown],
            "joint_m": np.linalg.norm(joint - survey[unknown], axis=1),
            "alone_m": np.array([np.linalg.norm(fit([i])[0] - survey[i]) for i in unknown]),
            "cost_survey": cost(residual(survey[unknown].ravel(), unknown)),
            "cost_fit": cost(residual(joint.ravel(), unknown))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one flight (0425-traj2), batch only")
    parser.add_argument("--factors", action="store_true",
                        help="also time the factor designs (stacked / per-measurement / C++ range pair) on 0425-traj2")
    parser.add_argument("--no-bound", action="store_true",
                        help="skip the mapping bound (true track fixed, A4..A7 fitted; reads the truth)")
    parser.add_argument("--data", type=Path, default=DATA, help="folder of the UTIL flights (default: %(default)s)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if not args.data.is_dir():
        print(f"UTIL flights not found at {args.data}", file=sys.stderr)
        return 2
    flights = FLIGHTS[1:2] if args.quick else FLIGHTS
    tof, tdoa_only = {"height_file": TOF_FILE}, {"height_file": ""}
    cases = [("batch", "batch", (), tdoa_only), ("isam2", "isam2", (), tdoa_only), ("map4", "batch", UNKNOWN, tdoa_only),
             ("batch+tof", "batch", (), tof), ("isam2+tof", "isam2", (), tof), ("map4+tof", "batch", UNKNOWN, tof)]
    if args.quick:
        cases = [cases[0], cases[3]]
    cfg = PairwiseConfig()
    print(f"{'flight':<12} {'case':<9} {'rmse_m':>7} {'median_m':>8} {'p95_m':>6} {'anchor_m':>8} "
          f"{'solve_s':>7} {'online_rmse_m':>13}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for flight in flights:
            for name, solver, unknown, extra in cases:
                out = Path(tmp) / f"{flight}-{len(unknown)}"
                if not out.exists():
                    import_util(args.data / f"{flight}.csv", args.data / "anchors_0425.npz", out,
                                unknown_anchors=unknown)
                ds = load_dataset(out)
                t0 = time.perf_counter()
                row = run_case(ds, solver, PairwiseConfig(**extra))
                row["wall"] = time.perf_counter() - t0
                rows.append((flight, name, row))
                online = f"{row['online_rmse']:13.3f}" if "online_rmse" in row else f"{'':>13}"
                anchor = f"{row['anchor']:8.3f}" if np.isfinite(row["anchor"]) else f"{'-':>8}"
                print(f"{flight:<12} {name:<9} {row['rmse']:7.3f} {row['median']:8.3f} {row['p95']:6.3f} "
                      f"{anchor} {row['time']:7.2f} {online}", flush=True)
        if args.factors:
            out = Path(tmp) / "factors"
            import_util(args.data / "0425-traj2.csv", args.data / "anchors_0425.npz", out)
            print("\nfactor designs, 0425-traj2, one Gauss-Newton iteration:")
            factor_timing(load_dataset(out), cfg)
        if not (args.quick or args.no_bound):
            print("\nmapping bound: the TRUE track fixed, A4..A7 fitted to the range differences (reads the truth; "
                  "not a result):")
            print(f"{'flight':<12} {'fit':<6} " + " ".join(f"{i:>6}" for i in ("A4", "A5", "A6", "A7"))
                  + f" {'worst_m':>8} {'cost at survey / fit':>21}")
            for flight in flights:
                bound = anchor_bound(load_dataset(Path(tmp) / f"{flight}-{len(UNKNOWN)}"), cfg)
                for fit, err in (("joint", bound["joint_m"]), ("alone", bound["alone_m"])):
                    costs = f"{bound['cost_survey']:10.1f} / {bound['cost_fit']:8.1f}" if fit == "joint" else ""
                    print(f"{flight:<12} {fit:<6} " + " ".join(f"{e:6.2f}" for e in err)
                          + f" {err.max():8.2f} {costs:>21}")
    for name, _, _, _ in cases:
        r = [row for _, n, row in rows if n == name]
        print(f"{'all':<12} {name:<9} max rmse {max(x['rmse'] for x in r):.3f}, "
              f"mean rmse {np.mean([x['rmse'] for x in r]):.3f}, total solve {sum(x['time'] for x in r):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
