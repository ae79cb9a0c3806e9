"""How fast a large trajectory is written, and how small, per format and compression.

Usage: python benchmarks/trajectory_io.py [--agents 10000] [--time 33] [--repeats 3]

Simulates one Reynolds flock of ``--agents`` agents (seed 8080, every time step kept)
and writes its positions and velocities (``(1, S+1, n, 2)`` float32 each) as

- ``npz stored``: ``numpy.savez`` (what ``neuroflock`` writes, ZIP_STORED);
- ``npz deflate L``: a ZIP_DEFLATED archive at levels 1 and 6 (6 is ``savez_compressed``);
- ``zarr blosc CNAME``: a zarr v3 group, chunks of 64 time steps, blosc with byte
  shuffle (lz4 and zstd, level 3);

printing the median wall seconds of ``--repeats`` writes, the size on disk and the ratio
to the stored npz. Float32 coordinates of a moving flock have noisy low mantissa bits,
so general-purpose compression gains little; shuffling bytes helps a little more.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _npz(level: int | None) -> Callable[[Path, dict[str, np.ndarray]], None]:
    def write(path: Path, arrays: dict[str, np.ndarray]) -> None:
        if level is None:
            np.savez(path, **arrays)
            return
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
            for k, a in arrays.items():
                with zf.open(f"{k}.npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, a)

    return write


def _zarr(cname: str) -> Callable[[Path, dict[str, np.ndarray]], None]:
    def write(path: Path, arrays: dict[str, np.ndarray]) -> None:
        import zarr
        from zarr.codecs import BloscCodec

        group = zarr.open_group(path, mode="w")
        for k, a in arrays.items():
            arr = group.create_array(
                k,
                shape=a.shape,
                dtype=a.dtype,
                chunks=(1, 64, *a.shape[2:]),
                compressors=[BloscCodec(cname=cname, clevel=3, shuffle="shuffle")],
            )
            arr[:] = a

    return write


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=10_000)
    ap.add_argument("--time", type=float, default=33.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from neuroflock import RunConfig, ScenarioConfig, simulate

    cfg = RunConfig(scenario=ScenarioConfig(agents=args.agents), runs=1, time=args.time, seed=8080)
    traj = simulate(cfg).trajectory
    arrays = {"pos": traj.pos, "vel": traj.vel}
    raw = sum(a.nbytes for a in arrays.values())
    print(f"{args.agents} agents, {traj.pos.shape[1]} time steps: {raw / 1e6:.1f} MB of float32")
    formats = {
        "npz stored": (_npz(None), ".npz"),
        "npz deflate 1": (_npz(1), ".npz"),
        "npz deflate 6": (_npz(6), ".npz"),
        "zarr blosc lz4": (_zarr("lz4"), ".zarr"),
        "zarr blosc zstd": (_zarr("zstd"), ".zarr"),
    }
    base = None
    with tempfile.TemporaryDirectory(prefix="nf-io-") as tmp:
        for name, (write, suffix) in formats.items():
            path = Path(tmp) / f"t{suffix}"
            times = []
            for _ in range(args.repeats):
                if path.exists():
                    shutil.rmtree(path) if path.is_dir() else path.unlink()
                t0 = time.perf_counter()
                write(path, arrays)
                times.append(time.perf_counter() - t0)
            sec, size = statistics.median(times), _size(path)
            base = base or (sec, size)
            print(
                f"{name:16s} {sec:7.3f} s ({sec / base[0]:5.1f} x stored), "
                f"{size / 1e6:7.1f} MB ({size / base[1]:.2f} of stored)",
                flush=True,
            )


if __name__ == "__main__":
    main()
