"""Benchmark of the MEMS-to-TLS alignment (`dataset.calibration.align`) against the plain
single-scale Open3D point-to-plane ICP a user would write first, on the same simulated stations
in one run.

    .venv/bin/python bench/bench_calibrate.py [--seeds 101 102 103 104] [--preset full]
        [--starts 20] [--global-starts 4] [--big-points 10000000] [--out bench/out/calibrate]
    # the global fallback on ten seeds (one start each), on the cheaper demo preset:
    .venv/bin/python bench/bench_calibrate.py --preset demo --seeds 101 102 103 104 105 106 \
        107 108 109 110 --global-starts 10 --big-points 0

Stations: the `full` preset (dense VZ-2000 scans, 0.08 degree steps; or `demo`, 0.15 degrees)
of held-out seeds (the tests use seed 0, the demo seed 7), with the camera shrunk to 1/16 of
the sensor (the camera plays no part in the alignment; it dominates the time of a
simulation). Captures are cached under --out (a `full` one takes about 3 minutes to simulate).
On `demo` the scans are too sparse for 5 mm everywhere: where the Tele-15 sees the street's
facades only at grazing angles, the lateral translation is weakly constrained and ends a few
mm off (the conditioning figure in the verdict shows it).

Measured, for both methods on the same inputs:
  1. accuracy from rig.yaml's guess (the preset's 0.5 m / 2 degree error): rotation (degrees)
     and translation (mm) errors against truth/truth.yaml, per station;
  2. convergence from that guess (all stations), from 2 m / 10 degrees (--starts random
     poses, spread over the stations) and, for the global fallback, from 10 m / 30 degrees
     (--global-starts poses): "converged" = within 0.01 degree and 5 mm of the truth (ours must
     also accept the station); the plain ICP's count within 0.1 degree / 5 cm is shown too;
  3. the time to align a scan of --big-points points (a station's scan replicated with 5 mm
     jitter up to that size), and to read it from LAS.
Times are wall clock with the CPU time of the process beside them (all its threads: Open3D's
ICP runs several).

The baseline (`plain_icp`): both clouds voxel-downsampled at 0.1 m, target normals from a
0.3 m / 30-neighbour search, `registration_icp` point-to-plane with one 1.0 m correspondence
distance and Open3D's default criteria (30 iterations), on the whole scan.
Timings depend on the machine's load: with other jobs on its 2 cores they are noisy.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

TOL_DEG, TOL_M = 0.01, 0.005
LOOSE_DEG, LOOSE_M = 0.1, 0.05


@dataclasses.dataclass(frozen=True)
class Station:
    name: str
    mems: np.ndarray  # (N, 3) lidar frame
    tls: np.ndarray  # (M, 3) tls frame
    T_true: np.ndarray  # T_lidar_tls
    T_init: np.ndarray  # rig.yaml's guess


def simulated_stations(seeds, preset_name: str, out: Path) -> list[Station]:
    from dataset.calibration import AccumulateConfig, accumulate, collect
    from dataset.tls import read_tls
    from rig.capture import open_capture
    from rig.recording import open_recording
    from rig.sim import PRESETS, load_truth, simulate

    preset = dataclasses.replace(
        PRESETS[preset_name], name=f"{preset_name}-bench", image_scale=0.0625
    )
    stations = []
    for seed in seeds:
        folder = out / f"{preset.name}-seed{seed}"
        if not (folder / "rig.yaml").exists():
            t = time.perf_counter()
            simulate(folder, preset, seed)
            print(f"simulated {folder} in {time.perf_counter() - t:.0f} s", flush=True)
        cap, truth = open_capture(folder), load_truth(folder)
        windows = {s.name: tuple(s.window_ns) for s in cap.rig.stations}
        with open_recording(cap.lidar_recording) as rec:
            data = collect(rec, windows, AccumulateConfig())
        for name in cap.station_names:
            acc = accumulate(data[name], AccumulateConfig())
            stations.append(Station(
                f"seed{seed}/{name}", acc.points, read_tls(cap.scan_path(name)).points,
                np.array(truth.station(name).T_lidar_tls), cap.T_lidar_tls_init(name),
            ))  # fmt: skip
    return stations


def plain_icp(mems: np.ndarray, tls: np.ndarray, T_lidar_tls_init: np.ndarray) -> np.ndarray:
    """The ICP a user writes first: one scale, one threshold, default criteria."""
    import open3d as o3d

    from rig.geometry import invert

    reg = o3d.pipelines.registration

    def cloud(p):
        c = o3d.geometry.PointCloud()
        c.points = o3d.utility.Vector3dVector(p)
        return c.voxel_down_sample(0.1)

    source, target = cloud(mems), cloud(tls)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=30))
    result = reg.registration_icp(source, target, 1.0, invert(T_lidar_tls_init),
                                  reg.TransformationEstimationPointToPlane())  # fmt: skip
    return invert(np.asarray(result.transformation))


def ours(mems, tls, T_lidar_tls_init):
    from dataset.calibration import align

    a = align(mems, tls, T_lidar_tls_init)
    return a.T_lidar_tls, a


def errors(T, T_true) -> tuple[float, float]:
    from rig.geometry import rotation_angle_deg, translation_error_m

    return float(rotation_angle_deg(T, T_true)), float(translation_error_m(T, T_true))


def starts(stations, n: int, trans_m: float, rot_deg: float, seed: int):
    """n (station, start pose) pairs spread evenly over the stations (in seed order: with
    --global-starts 10 and ten seeds, one start per seed)."""
    from rig.geometry import random_perturbation

    rng = np.random.default_rng(seed)
    picks = (
        [stations[(i * len(stations)) // n] for i in range(n)]
        if n <= len(stations)
        else [stations[i % len(stations)] for i in range(n)]
    )
    return [(st, st.T_true @ random_perturbation(rng, trans_m, rot_deg)) for st in picks]


def run_both(cases):
    """Per case: (station, our alignment, our errors, our seconds, plain errors, plain seconds,
    our CPU seconds, plain CPU seconds)."""
    rows = []
    for st, T0 in cases:
        t, c = time.perf_counter(), time.process_time()
        T, a = ours(st.mems, st.tls, T0)
        t_ours, c_ours = time.perf_counter() - t, time.process_time() - c
        e_ours = errors(T, st.T_true)
        t, c = time.perf_counter(), time.process_time()
        T_plain = plain_icp(st.mems, st.tls, T0)
        t_plain, c_plain = time.perf_counter() - t, time.process_time() - c
        e_plain = errors(T_plain, st.T_true)
        rows.append((st, a, e_ours, t_ours, e_plain, t_plain, c_ours, c_plain))
        ok = a.accepted and e_ours[0] < TOL_DEG and e_ours[1] < TOL_M
        print(f"  {st.name}: ours {e_ours[0]:.4f} deg {e_ours[1] * 1000:.2f} mm "
              f"{'ok' if ok else 'FAIL ' + a.reason[:60]} ({t_ours:.1f} s, {a.method}) | plain "
              f"{e_plain[0]:.4f} deg {e_plain[1] * 1000:.1f} mm ({t_plain:.1f} s)", flush=True)  # fmt: skip
    return rows


def counts(rows):
    ours_ok = sum(a.accepted and e[0] < TOL_DEG and e[1] < TOL_M for _, a, e, *_ in rows)
    plain_ok = sum(r[4][0] < TOL_DEG and r[4][1] < TOL_M for r in rows)
    plain_loose = sum(r[4][0] < LOOSE_DEG and r[4][1] < LOOSE_M for r in rows)
    return ours_ok, plain_ok, plain_loose


def big_scan(station: Station, n: int, rng) -> np.ndarray:
    reps = int(np.ceil(n / len(station.tls)))
    pts = np.concatenate(
        [station.tls + rng.normal(0, 0.005, station.tls.shape) for _ in range(reps)]
    )
    return pts[:n]


def time_big(station: Station, n: int, out: Path):
    import laspy

    from dataset.tls import read_tls

    pts = big_scan(station, n, np.random.default_rng(0))
    path = out / f"big_{n}.las"
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, np.floor(pts.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.write(path)
    t = time.perf_counter()
    scan = read_tls(path)
    t_read = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    T, a = ours(station.mems, scan.points, station.T_init)
    t_ours, cpu_ours = time.perf_counter() - t, time.process_time() - c
    e = errors(T, station.T_true)
    t, c = time.perf_counter(), time.process_time()
    plain_icp(station.mems, scan.points, station.T_init)
    t_plain, cpu_plain = time.perf_counter() - t, time.process_time() - c
    path.unlink()
    return len(scan), t_read, t_ours, cpu_ours, t_plain, cpu_plain, e, a


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104])
    parser.add_argument("--preset", choices=["demo", "full"], default="full")
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--global-starts", type=int, default=4)
    parser.add_argument("--big-points", type=int, default=10_000_000)
    parser.add_argument("--out", type=Path, default=Path("bench/out/calibrate"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    stations = simulated_stations(args.seeds, args.preset, args.out)
    print(f"{len(stations)} stations, seeds {args.seeds}, preset {args.preset}")

    print("1-2. from rig.yaml's guess (0.5 m / 2 deg):")
    guess = run_both([(st, st.T_init) for st in stations])
    print(f"3. from 2 m / 10 deg, {args.starts} starts:")
    wide = run_both(starts(stations, args.starts, 2.0, 10.0, seed=1))
    print(f"4. global fallback from 10 m / 30 deg, {args.global_starts} starts:")
    far = run_both(starts(stations, args.global_starts, 10.0, 30.0, seed=2))
    big = None
    if args.big_points:
        print(f"5. a {args.big_points:,}-point scan:", flush=True)
        big = time_big(stations[0], args.big_points, args.out)

    rot_o = np.array([r[2][0] for r in guess])
    tr_o = np.array([r[2][1] for r in guess]) * 1000
    rot_p = np.array([r[4][0] for r in guess])
    tr_p = np.array([r[4][1] for r in guess]) * 1000
    c_guess, c_wide, c_far = counts(guess), counts(wide), counts(far)
    print(f"load average during the run (1, 5, 15 min): {os.getloadavg()}")
    t_o = np.median([r[3] for r in guess])
    t_p = np.median([r[5] for r in guess])
    line = "{:<46} {:>22} {:>22} {:>10}"
    print()
    print(line.format("", "ours (align)", "plain Open3D ICP", "plain/ours"))
    print(line.format("rotation error, median / max (deg)", f"{np.median(rot_o):.4f} / {rot_o.max():.4f}",
                      f"{np.median(rot_p):.4f} / {rot_p.max():.4f}", f"{np.median(rot_p) / np.median(rot_o):.0f}x"))  # fmt: skip
    print(line.format("translation error, median / max (mm)", f"{np.median(tr_o):.2f} / {tr_o.max():.2f}",
                      f"{np.median(tr_p):.1f} / {tr_p.max():.1f}", f"{np.median(tr_p) / np.median(tr_o):.0f}x"))  # fmt: skip
    for label, (o, p, loose), total in (
        ("converged from 0.5 m / 2 deg (rig.yaml)", c_guess, len(guess)),
        ("converged from 2 m / 10 deg", c_wide, len(wide)),
        ("converged from 10 m / 30 deg", c_far, len(far)),
    ):
        print(line.format(label, f"{o} / {total}", f"{p} / {total} ({loose} loose)", ""))
    print(
        line.format("time per station, median (s)", f"{t_o:.1f}", f"{t_p:.1f}", f"{t_p / t_o:.2f}")
    )
    c_o, c_p = np.median([r[6] for r in guess]), np.median([r[7] for r in guess])
    print(
        line.format("  (its CPU time, median (s))", f"{c_o:.1f}", f"{c_p:.1f}", f"{c_p / c_o:.2f}")
    )
    if big is not None:
        n, t_read, t_ours, cpu_ours, t_plain, cpu_plain, e_big, a_big = big
        print(line.format(f"align a {n:,}-point scan (s)", f"{t_ours:.1f}", f"{t_plain:.1f}",
                          f"{t_plain / t_ours:.2f}"))  # fmt: skip
        print(line.format("  (its CPU time, all threads (s))", f"{cpu_ours:.1f}", f"{cpu_plain:.1f}",
                          f"{cpu_plain / cpu_ours:.2f}"))  # fmt: skip
        print(line.format("  (its error: deg / mm; verdict)", f"{e_big[0]:.4f} / {e_big[1] * 1000:.2f}",
                          "accepted" if a_big.accepted else a_big.reason[:20], ""))  # fmt: skip
        print(line.format("read it from LAS (s)", f"{t_read:.1f}", "", ""))
    print(f"\nconverged: within {TOL_DEG} deg and {TOL_M * 1000:.0f} mm of truth (ours: and accepted); "
          f"loose: within {LOOSE_DEG} deg and {LOOSE_M * 100:.0f} cm")  # fmt: skip


if __name__ == "__main__":
    main()
