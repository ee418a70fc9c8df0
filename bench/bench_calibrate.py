"""Benchmark of the MEMS-to-TLS alignment (`dataset.calibration.align`) against two peers on
the same simulated stations in one run: the plain single-scale Open3D point-to-plane ICP a
user would write first, and small_gicp's point-to-plane ICP (`pip install small-gicp`, the
`bench` extra).

    .venv/bin/python bench/bench_calibrate.py [--seeds 101 102 103 104] [--preset full]
        [--starts 20] [--global-starts 4] [--big-points 10000000] [--out bench/out/calibrate]
    # the global fallback on ten seeds (one start each), on the cheaper demo preset:
    .venv/bin/python bench/bench_calibrate.py --preset demo --seeds 101 102 103 104 105 106 \
        107 108 109 110 --global-starts 10 --big-points 0

Stations: the `full` preset (dense VZ-2000 scans, 0.08 degree steps; `demo`, 0.15 degrees;
`tiny`, 0.4 degrees) of held-out seeds (the tests use seed 0, the demo seed 7), with the camera
shrunk to 1/16 of the sensor (the camera plays no part in the alignment; it dominates the time
of a simulation). Captures are cached under --out (a `full` one takes a minute or more to
simulate).

Measured, for all three on the same inputs:
  1. accuracy from rig.yaml's guess (the preset's 0.5 m / 2 degree error): rotation (degrees)
     and translation (mm) errors against truth/truth.yaml, per station;
  2. convergence from that guess (all stations), from 2 m / 10 degrees (--starts random
     poses, spread over the stations) and, for the global fallback, from 10 m / 30 degrees
     (--global-starts poses): "converged" = within 0.01 degree and 5 mm of the truth (ours must
     also accept the station); the peers' count within 0.1 degree / 5 cm is shown too;
  3. ours only: how many accepted stations lie inside their 95 % error bound, and the median
     bound over the median error;
  4. the time per station from the guess and of the global fallback, and the time to align a
     scan of --big-points points (a station's scan replicated with 5 mm jitter up to that
     size), and to read it from LAS.
Times are wall clock with the CPU time of the process beside them (all its threads: Open3D's
ICP runs several; small_gicp is given one).

The peers: both clouds voxel-downsampled at 0.1 m, point-to-plane with one 1.0 m
correspondence distance on the whole scan; Open3D with target normals from a 0.3 m /
30-neighbour search and its default criteria (30 iterations), small_gicp with its own
normals (`small_gicp.align`, `PLANE_ICP`, 30 iterations at most).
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


def small_gicp_icp(mems: np.ndarray, tls: np.ndarray, T_lidar_tls_init: np.ndarray) -> np.ndarray:
    """small_gicp's point-to-plane ICP as its README calls it: its own downsampling (0.1 m, as
    the plain Open3D peer) and normals, one 1.0 m correspondence distance, on the whole scan,
    one thread (as the machine's share)."""
    import small_gicp

    from rig.geometry import invert

    result = small_gicp.align(
        np.ascontiguousarray(tls, np.float64), np.ascontiguousarray(mems, np.float64),
        invert(T_lidar_tls_init), registration_type="PLANE_ICP", downsampling_resolution=0.1,
        max_correspondence_distance=1.0, num_threads=1, max_iterations=30,
    )  # fmt: skip
    return invert(np.asarray(result.T_target_source))


PEERS = {"plain Open3D": plain_icp, "small_gicp": small_gicp_icp}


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


def _timed(fn, *args):
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - t, time.process_time() - c


def run_all(cases):
    """Per case: (station, our alignment, our errors, our seconds, our CPU seconds, and per
    peer (errors, seconds, CPU seconds))."""
    rows = []
    for st, T0 in cases:
        (T, a), t_ours, c_ours = _timed(ours, st.mems, st.tls, T0)
        e_ours = errors(T, st.T_true)
        peers = {}
        for label, fn in PEERS.items():
            T_peer, t_peer, c_peer = _timed(fn, st.mems, st.tls, T0)
            peers[label] = (errors(T_peer, st.T_true), t_peer, c_peer)
        rows.append((st, a, e_ours, t_ours, c_ours, peers))
        ok = a.accepted and e_ours[0] < TOL_DEG and e_ours[1] < TOL_M
        q = a.quality
        inside = e_ours[0] <= q.bound95_rotation_deg and e_ours[1] <= q.bound95_translation_m
        text = " | ".join(f"{k} {e[0]:.4f} deg {e[1] * 1000:.1f} mm ({t:.1f} s)"
                          for k, (e, t, _) in peers.items())  # fmt: skip
        print(f"  {st.name}: ours {e_ours[0]:.4f} deg {e_ours[1] * 1000:.2f} mm "
              f"{'ok' if ok else 'FAIL ' + a.reason[:60]} (bound {q.bound95_rotation_deg:.4f} deg "
              f"{q.bound95_translation_m * 1000:.1f} mm, {'inside' if inside else 'OUTSIDE'}; "
              f"{t_ours:.1f} s, {c_ours:.1f} s CPU, {a.method}) | {text}", flush=True)  # fmt: skip
    return rows


def counts(rows):
    """(ours within tolerance and accepted, {peer: (within tolerance, within the loose one)})."""
    ours_ok = sum(a.accepted and e[0] < TOL_DEG and e[1] < TOL_M for _, a, e, *_ in rows)
    peers = {
        k: (
            sum(r[5][k][0][0] < TOL_DEG and r[5][k][0][1] < TOL_M for r in rows),
            sum(r[5][k][0][0] < LOOSE_DEG and r[5][k][0][1] < LOOSE_M for r in rows),
        )
        for k in PEERS
    }
    return ours_ok, peers


def bound_figures(rows):
    """Of the accepted stations: (n, inside the bound, median bound / median error: rotation,
    translation)."""
    acc = [(e, r[1].quality) for r in rows for e in [r[2]] if r[1].accepted]
    if not acc:
        return 0, 0, float("nan"), float("nan")
    inside = sum(e[0] <= q.bound95_rotation_deg and e[1] <= q.bound95_translation_m
                 for e, q in acc)  # fmt: skip
    rot = np.median([q.bound95_rotation_deg for _, q in acc]) / np.median([e[0] for e, _ in acc])
    tr = np.median([q.bound95_translation_m for _, q in acc]) / np.median([e[1] for e, _ in acc])
    return len(acc), inside, float(rot), float(tr)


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


def _median(rows, key):
    return float(np.median([key(r) for r in rows]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104])
    parser.add_argument("--preset", choices=["tiny", "demo", "full"], default="full")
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
    guess = run_all([(st, st.T_init) for st in stations])
    print(f"3. from 2 m / 10 deg, {args.starts} starts:")
    wide = run_all(starts(stations, args.starts, 2.0, 10.0, seed=1))
    print(f"4. global fallback from 10 m / 30 deg, {args.global_starts} starts:")
    far = run_all(starts(stations, args.global_starts, 10.0, 30.0, seed=2))
    big = None
    if args.big_points:
        print(f"5. a {args.big_points:,}-point scan:", flush=True)
        big = time_big(stations[0], args.big_points, args.out)

    print(f"load average during the run (1, 5, 15 min): {os.getloadavg()}")
    line = "{:<44} {:>22} {:>26} {:>26}"
    print()
    print(line.format("", "ours (align)", "plain Open3D ICP (x ours)", "small_gicp (x ours)"))

    def err_row(label, j, scale, fmt):
        o = np.array([r[2][j] for r in guess]) * scale
        cells = []
        for k in PEERS:
            p_ = np.array([r[5][k][0][j] for r in guess]) * scale
            cells.append(f"{fmt(np.median(p_))} / {fmt(p_.max())}")
        print(line.format(label, f"{fmt(np.median(o))} / {fmt(o.max())}", *cells))

    err_row("rotation error, median / max (deg)", 0, 1.0, lambda x: f"{x:.4f}")
    err_row("translation error, median / max (mm)", 1, 1000.0, lambda x: f"{x:.2f}")
    for label, rows in (("converged from 0.5 m / 2 deg (rig.yaml)", guess),
                        ("converged from 2 m / 10 deg", wide),
                        ("converged from 10 m / 30 deg", far)):  # fmt: skip
        o, peers = counts(rows)
        print(line.format(label, f"{o} / {len(rows)}",
                          *[f"{p} / {len(rows)} ({loose} loose)" for p, loose in peers.values()]))  # fmt: skip
    n, inside, r_rot, r_tr = bound_figures(guess + wide + far)
    print(line.format("inside its 95 % bound (accepted)", f"{inside} / {n}", "-", "-"))
    print(line.format("  median bound / median error (rot, tr)", f"{r_rot:.1f}, {r_tr:.1f}",
                      "-", "-"))  # fmt: skip
    for label, rows in (("time per station from the guess, median (s)", guess),
                        ("time of the global fallback, median (s)", far)):  # fmt: skip
        if not rows:
            continue
        t_o, c_o = _median(rows, lambda r: r[3]), _median(rows, lambda r: r[4])
        cells, cpu = [], []
        for k in PEERS:
            t_p = _median(rows, lambda r, k=k: r[5][k][1])
            c_p = _median(rows, lambda r, k=k: r[5][k][2])
            cells.append(f"{t_p:.1f} ({t_p / t_o:.2f})")
            cpu.append(f"{c_p:.1f} ({c_p / c_o:.2f})")
        print(line.format(label, f"{t_o:.1f}", *cells))
        print(line.format("  (its CPU time, all threads (s))", f"{c_o:.1f}", *cpu))
    if big is not None:
        n, t_read, t_ours, cpu_ours, t_plain, cpu_plain, e_big, a_big = big
        print(line.format(f"align a {n:,}-point scan (s)", f"{t_ours:.1f}",
                          f"{t_plain:.1f} ({t_plain / t_ours:.2f})", ""))  # fmt: skip
        print(line.format("  (its CPU time, all threads (s))", f"{cpu_ours:.1f}",
                          f"{cpu_plain:.1f} ({cpu_plain / cpu_ours:.2f})", ""))  # fmt: skip
        print(line.format("  (its error: deg / mm; verdict)", f"{e_big[0]:.4f} / {e_big[1] * 1000:.2f}",
                          "accepted" if a_big.accepted else a_big.reason[:20], ""))  # fmt: skip
        print(line.format("read it from LAS (s)", f"{t_read:.1f}", "", ""))
    print(f"\nconverged: within {TOL_DEG} deg and {TOL_M * 1000:.0f} mm of truth (ours: and accepted); "
          f"loose: within {LOOSE_DEG} deg and {LOOSE_M * 100:.0f} cm")  # fmt: skip


if __name__ == "__main__":
    main()
