"""The tiled (out-of-core) statistical outlier filter against the untiled one; peak memory.

Three runs, each in a fresh subprocess so ``ru_maxrss`` is that run's own peak:

* **untiled** at 9 M points: ``statistical_outlier_filter`` (the default engine, Open3D
  candidates with float64 distances) on the cloud of ``benchmarks/bench_filter.py`` (the analytic
  corridor at 8534 beams x 1061 profiles, 95 Hz, push-and-roll with an off-centre mass, 1 mm range
  noise, rebuilt per point with the true theta);
* **tiled** at 9 M points: the same cloud fed to :class:`TiledOutlierFilter` in chunks of
  512 profiles (the streaming pipeline's), its decisions compared with the untiled ones;
* **streamed**: a longer capture of the same corridor (end wall at 100 m) generated and rebuilt
  512 profiles at a time, each chunk added and dropped, so the cloud is never whole in memory.

Optionally (``--scipy``) the untiled filter with scipy's float64 tree too. The table goes into a
section of ``benchmarks/results/filter.md`` (the rest of the file is kept). Run:
``python -m benchmarks.bench_filter_tiled [--points 50e6] [--scipy]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from vilma_opt.config import ReconstructMode
from vilma_opt.model import Cloud, ThetaSeries
from vilma_opt.reconstruct import reconstruct
from vilma_opt.testing.analytic import Corridor, Motion, analytic_capture, small_device

MOTION = Motion(
    knots=((0.0, 0.0), (0.3, 0.0), (0.6, 6.5), (5.5, 3.5), (5.8, 6.5), (11.5, 3.0)),
    mass_wobble=0.25,
)
CHUNK_PROFILES = 512  # vilma_opt.run.CHUNK_PROFILES
SECTION = "## Tiled (out-of-core) outlier removal"


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _peak_rss_mb() -> float:
    """This process's own peak resident size: VmHWM. (``ru_maxrss`` would do, but Linux carries it
    over from the parent through fork and exec, and the parent holds the 9 M cloud.)"""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _rss_mb() -> float:
    with open("/proc/self/statm", encoding="ascii") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _build_9m(path: Path) -> int:
    device = small_device(beams=8534)
    ac = analytic_capture(MOTION, 1061 / device.profile_rate_hz, device=device, noise_m=0.001)
    cloud = reconstruct(ac.capture, ac.truth(), device, ReconstructMode.PER_POINT)
    np.savez(
        path,
        xyz=cloud.points_xyz,
        t=cloud.t_s,
        i=cloud.intensity,
        p=cloud.profile_index,
        b=cloud.beam_index,
    )
    return len(cloud)


def _load(path: Path) -> Cloud:
    z = np.load(path)
    return Cloud(
        points_xyz=z["xyz"], t_s=z["t"], intensity=z["i"], profile_index=z["p"], beam_index=z["b"]
    )


# -- the runs (each in its own process) ----------------------------------------------------------


def run_untiled(work: Path, engine: str) -> dict:
    from vilma_opt.filtering import statistical_outlier_filter

    cloud = _load(work / "cloud.npz")
    base = _rss_mb()
    t, c = time.perf_counter(), _cpu_s()
    res = statistical_outlier_filter(cloud, engine=engine)
    seconds, cpu = time.perf_counter() - t, _cpu_s() - c
    np.save(work / f"keep_untiled_{engine}.npy", res.keep)
    return {
        "points": len(cloud),
        "seconds": seconds,
        "cpu_s": cpu,
        "kept": int(res.keep.sum()),
        "threshold_m": res.threshold_m,
        "rss_before_mb": base,
        "peak_rss_mb": _peak_rss_mb(),
    }


def run_tiled(work: Path) -> dict:
    from vilma_opt.filtering import TiledOutlierFilter

    cloud = _load(work / "cloud.npz")
    base = _rss_mb()
    t, c = time.perf_counter(), _cpu_s()
    f = TiledOutlierFilter(work, track_index=True)
    prof = cloud.profile_index
    bounds = np.searchsorted(prof, np.arange(0, int(prof.max()) + CHUNK_PROFILES, CHUNK_PROFILES))
    for a, b in itertools.pairwise(bounds):
        f.add(cloud.select(slice(int(a), int(b))))
    keep = np.zeros(len(cloud), bool)
    order_ok = True
    for tile in f.finish_tiles():
        keep[tile.index] = tile.keep
        order_ok &= bool(np.array_equal(tile.cloud.t_s, cloud.t_s[tile.index]))
    seconds, cpu = time.perf_counter() - t, _cpu_s() - c
    np.save(work / "keep_tiled.npy", keep)
    return {
        "points": len(cloud),
        "seconds": seconds,
        "cpu_s": cpu,
        "kept": int(keep.sum()),
        "payload_ok": order_ok,
        "rss_before_mb": base,
        "peak_rss_mb": _peak_rss_mb(),
        "stats": f.stats(),
    }


@dataclass(frozen=True)
class _Shifted:
    """MOTION's theta from ``t0_s`` on, on a clock starting at 0 (one chunk of a long capture)."""

    base: Motion
    t0_s: float

    def theta(self, t_s):
        return self.base.theta(np.asarray(t_s, float) + self.t0_s)

    def truth(self, t0_s: float, t1_s: float, rate_hz: float = 20_000.0) -> ThetaSeries:
        t = np.arange(t0_s, t1_s, 1.0 / rate_hz)
        return ThetaSeries(t_s=t, theta_rad=self.theta(t))


def _long_motion(seconds: float) -> Motion:
    """MOTION's push and roll, repeated every 11.5 s (a push at the start of each period)."""
    knots: list[tuple[float, float]] = [(0.0, 0.0), (0.3, 0.0)]
    t = 0.0
    while t < seconds:
        knots += [(t + 0.6, 6.5), (t + 5.5, 3.5), (t + 5.8, 6.5), (t + 11.4, 3.0)]
        t += 11.5
    return Motion(knots=tuple(knots), mass_wobble=0.25)


def run_streamed(work: Path, points: float) -> dict:
    from vilma_opt.filtering import TiledOutlierFilter

    device = small_device(beams=8534)
    corridor = Corridor(end_wall_y_m=100.0)
    rate = device.profile_rate_hz
    per_profile = 8534 * 0.9  # measured below; only sets how many chunks to make
    n_chunks = max(1, int(np.ceil(points / per_profile / CHUNK_PROFILES)))
    motion = _long_motion(n_chunks * CHUNK_PROFILES / rate + 1.0)
    base = _rss_mb()
    t, c = time.perf_counter(), _cpu_s()
    f = TiledOutlierFilter(work)
    n_in = 0
    gen_s = 0.0
    for k in range(n_chunks):
        g = time.perf_counter()
        t0 = k * CHUNK_PROFILES / rate
        ac = analytic_capture(
            _Shifted(motion, t0),
            CHUNK_PROFILES / rate,
            device=device,
            corridor=corridor,
            noise_m=0.001,
            seed=k,
        )
        part = reconstruct(ac.capture, ac.truth(), device, ReconstructMode.PER_POINT)
        del ac
        part = Cloud(
            points_xyz=part.points_xyz,
            t_s=part.t_s + t0,
            intensity=part.intensity,
            profile_index=part.profile_index + k * CHUNK_PROFILES,
            beam_index=part.beam_index,
        )
        gen_s += time.perf_counter() - g
        n_in += len(part)
        f.add(part)
        del part
        if n_in >= points:
            break
    kept = sum(len(cloud) for cloud in f.finish())
    seconds, cpu = time.perf_counter() - t, _cpu_s() - c
    return {
        "points": n_in,
        "chunks": k + 1,
        "seconds": seconds,
        "generate_s": gen_s,
        "cpu_s": cpu,
        "kept": kept,
        "rss_before_mb": base,
        "peak_rss_mb": _peak_rss_mb(),
        "stats": f.stats(),
    }


def _child(mode: str, work: Path, arg: str) -> dict:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.bench_filter_tiled",
            "--child",
            mode,
            "--work",
            str(work.resolve()),
            "--arg",
            arg,
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- the report ----------------------------------------------------------------------------------


def main(points: float, with_scipy: bool) -> None:
    with tempfile.TemporaryDirectory(prefix="bench-tiled-") as tmp:
        work = Path(tmp)
        t = time.perf_counter()
        n9 = _build_9m(work / "cloud.npz")
        print(f"{n9:,} points in {time.perf_counter() - t:.1f} s", flush=True)
        runs = {}
        runs["untiled"] = _child("untiled", work, "open3d")
        print("untiled", runs["untiled"], flush=True)
        runs["tiled"] = _child("tiled", work, "")
        print("tiled", runs["tiled"], flush=True)
        if with_scipy:
            runs["scipy"] = _child("untiled", work, "scipy")
            print("scipy", runs["scipy"], flush=True)
        keep_u = np.load(work / "keep_untiled_open3d.npy")
        keep_t = np.load(work / "keep_tiled.npy")
        differ = int(np.count_nonzero(keep_u != keep_t))
        differ_scipy = None
        if with_scipy:
            differ_scipy = int(np.count_nonzero(np.load(work / "keep_untiled_scipy.npy") != keep_u))
        (work / "cloud.npz").unlink()
        runs["streamed"] = _child("streamed", work, str(points))
        print("streamed", runs["streamed"], flush=True)
    _write(runs, differ, differ_scipy)


def _row(name: str, r: dict) -> str:
    st = r.get("stats", {})
    tiles = f"{st['tiles']}" if st else "-"
    tile = f"{st['tile_m']:.2f} / {st['margin_m']:.3f}" if st else "-"
    recomputed = f"{st['points_recomputed']:,}" if st else "-"
    biggest = f"{st['max_tile_points']:,} / {st['max_region_points']:,}" if st else "-"
    spill = f"{st['spill_bytes'] / 2**30:.2f}" if st else "-"
    return (
        f"| {name} | {r['points']:,} | {r['seconds']:.0f} | {r['cpu_s']:.0f} | "
        f"{r['points'] / r['seconds'] / 1e3:.0f} | {r['peak_rss_mb']:.0f} | "
        f"{r['rss_before_mb']:.0f} | {tiles} | {tile} | {biggest} | {recomputed} | {spill} |"
    )


def _write(runs: dict, differ: int, differ_scipy: int | None) -> None:
    load = os.getloadavg()
    lines = [
        SECTION,
        "",
        (
            "Written by `benchmarks/bench_filter_tiled.py`. Each run is a fresh process; peak RSS "
            "is its own high-water mark (VmHWM: `ru_maxrss` would include the parent's, which "
            "Linux carries over through fork and exec), of the whole process, including the "
            "input cloud where it is loaded ('RSS before' is the resident size just before the "
            "filter starts). The 9 M cloud is "
            "the one above, fed to the tiled filter in chunks of 512 profiles; the streamed one "
            "is a longer capture of the corridor (end wall at 100 m), generated, rebuilt and "
            "added 512 profiles at a time, never whole in memory. Defaults: open3d engine, "
            "tile_points = 4 M, tile side and margin from the first chunk."
        ),
        "",
        (
            f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            "shared: other jobs ran at the same time (load average "
            f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} at the end), so wall times are "
            "upper bounds; CPU seconds are the process's user + system time."
        ),
        "",
        (
            "| run | points | seconds | CPU s | k points/s | peak RSS MB | RSS before MB | tiles "
            "| tile / margin m | most points: tile / region | recomputed | spill GiB |"
        ),
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        _row("untiled, open3d engine (exact distances)", runs["untiled"]),
    ]
    if "scipy" in runs:
        lines.append(_row("untiled, scipy cKDTree (float64 reference)", runs["scipy"]))
    lines += [
        _row("tiled, 9 M in 512-profile chunks", runs["tiled"]),
        _row("tiled, streamed", runs["streamed"]),
        "",
        (
            f"Tiled vs untiled at 9 M: {differ} decisions differ (of "
            f"{runs['tiled']['points']:,}); threshold {runs['tiled']['stats']['threshold_m']!r} m "
            f"tiled, {runs['untiled']['threshold_m']!r} m untiled."
        ),
    ]
    if differ_scipy is not None:
        lines.append(
            f"open3d vs scipy engine (untiled, 9 M): {differ_scipy} decisions differ; threshold "
            f"{runs['scipy']['threshold_m']!r} m."
        )
    s = runs["streamed"]
    lines += [
        "",
        (
            f"Streamed: {s['chunks']} chunks; {s['generate_s']:.0f} s of the {s['seconds']:.0f} s "
            f"generated and rebuilt the capture; spilling {s['stats']['seconds_add']:.0f} s, "
            f"splitting {s['stats']['seconds_split']:.0f} s, search (pass 1) "
            f"{s['stats']['seconds_search']:.0f} s, output (pass 2) "
            f"{s['stats']['seconds_output']:.0f} s; kept {s['kept'] / s['points']:.4f}; tiles "
            f"split {s['stats']['tiles_split']}; largest resident size seen inside finish() "
            f"{s['stats']['peak_rss_bytes'] / 2**20:.0f} MB."
        ),
        "",
    ]
    out = ROOT / "benchmarks" / "results" / "filter.md"
    text = out.read_text(encoding="utf-8") if out.exists() else ""
    if SECTION in text:
        text = text[: text.index(SECTION)].rstrip("\n") + "\n"
    if "(default: Open3D nanoflann k-d tree, float32)" in text:  # the table above is older
        lines += [
            (
                "The first table predates exact distances in the open3d engine: its paper-kdtree "
                "row took float32 distances (mu_p within 5e-4 relative, decisions equal to the "
                "exact ones to 5 digits). The engine now recomputes the candidates' distances in "
                "float64 and "
                "asks float32 near-ties again; measured against the float32 path on a third of "
                "the cloud (3.0 M points, runs interleaved): 29 s CPU instead of 23.6 s (+22 %)."
            ),
            "",
        ]
    out.write_text(text.rstrip("\n") + "\n\n" + "\n".join(lines), encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=float, default=50e6, help="streamed run's size")
    ap.add_argument("--scipy", action="store_true", help="also the untiled scipy run (~3 min)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--arg", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        work = Path(args.work)
        if args.child == "untiled":
            result = run_untiled(work, args.arg)
        elif args.child == "tiled":
            result = run_tiled(work)
        else:
            result = run_streamed(work, float(args.arg))
        print(json.dumps(result))
    else:
        main(args.points, args.scipy)
