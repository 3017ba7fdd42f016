"""Before and after a restructuring: do the trajectories stay byte for byte the same?

Runs ``iloco run`` in every mode on the simulator's scenarios and on every folder of
``../shared/data`` (skipping what is absent, saying so), and records the SHA-256 of each
trajectory file in ``DIR/manifest.json``. ``--compare BASE`` then sets every case beside the
same case of an earlier manifest: byte-identical, or the largest difference of any number in
the file (a changed summation order shows as ~1e-12, a changed result as much more).

Each case runs in its own ``iloco`` process, so that the code under test is whatever
``python -m iloco`` imports: point ``PYTHONPATH`` at a worktree of the old commit to record
the baseline.

    git worktree add /tmp/base HEAD
    PYTHONPATH=/tmp/base python bench/bench_equivalence.py --out /tmp/eq-base
    python bench/bench_equivalence.py --out /tmp/eq-new --compare /tmp/eq-base

``--benches`` adds the inputs and calls of ``bench/bench_fused.py`` (60 s room loop with the
app's stamps and Stray, through ``Slam`` with the prefetch) and ``bench/bench_vo.py`` (60 s
room loop, textureless and fast turns, and the 3D Scanner head, through ``RgbdOdometry``
with and without its ICP fallback), with only the calls both versions have.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ILOCO_SHARED_DATA", ROOT.parent / "shared" / "data"))
FILES = ("trajectory.tum", "trajectory_online.tum")

#: (name, source, mode, source options). The simulator's cases are short enough for a
#: restructuring's every step; ``--full`` adds bench_fused's 60 s room loop.
SIM_CASES = [
    ("room-20-fused", "sim:room-loop", "fused", ["duration=20", "timing=app"]),
    ("room-20-vo", "sim:room-loop", "vo", ["duration=20"]),
    ("room-20-icp", "sim:room-loop", "icp", ["duration=20"]),
    ("room-20-imu", "sim:room-loop", "imu", ["duration=20", "timing=app"]),
    ("textureless-10-vo", "sim:textureless", "vo", ["duration=10"]),
    ("textureless-10-fused", "sim:textureless", "fused", ["duration=10"]),
    ("fast-turns-10-vo", "sim:fast-turns", "vo", ["duration=10"]),
    ("fast-turns-10-fused", "sim:fast-turns", "fused", ["duration=10"]),
]
FULL_CASES = [("room-60-fused", "sim:room-loop", "fused", ["duration=60", "timing=app"])]
#: folder -> the modes it can run (the modes whose inputs it has), and its loader's options.
SHARED_CASES: dict[str, tuple[list[str], list[str]]] = {
    "iphone-stray-16s": (["fused", "icp", "imu"], []),
    "iphone-3dscanner-head": (["vo", "icp"], []),
    "iphone-arkit-imu-44s": (["imu"], []),
    "euroc-v1_01-micro": (["fused", "vo", "imu"], []),
    "kinect-rgbd-5": (["vo", "icp"], ["fx=518", "fy=519", "cx=325.5", "cy=253.5"]),
}


#: bench_fused's and bench_vo's runs: (name, source, options, estimator) for :func:`bench_worker`.
BENCH_CASES = [
    ("bench-fused-room-60", "sim:room-loop", {"duration": 60.0, "timing": "app"}, "slam"),
    ("bench-fused-stray", "iphone-stray-16s", {}, "slam"),
    *(
        (f"bench-vo-{scenario}-60{suffix}", f"sim:{scenario}", {"duration": 60.0}, kind)
        for scenario in ("room-loop", "textureless", "fast-turns")
        for suffix, kind in (("", "vo"), ("-no-icp", "vo-no-icp"))
    ),
    ("bench-vo-3dscanner", "iphone-3dscanner-head", {}, "vo"),
    ("bench-vo-3dscanner-no-icp", "iphone-3dscanner-head", {}, "vo-no-icp"),
]


def bench_worker(out: Path, source: str, options: dict, kind: str) -> None:
    """One bench run in this process (whatever code it imports); its trajectories as TUM."""
    from iloco.pipeline import prefetched
    from iloco.sources.registry import open_source
    from iloco.trajectory_io import write_tum

    if not source.startswith("sim:"):
        source = str(SHARED / source)
    src = open_source(source, **options)
    out.mkdir(parents=True, exist_ok=True)
    if kind == "slam":
        from iloco.slam import Slam

        slam = Slam(metadata=src.metadata)
        for event in prefetched(src.events(), slam.prepare, separate_reader=True):
            slam.process(event)
        slam.finish()
        write_tum(out / FILES[0], slam.final_trajectory())
        write_tum(out / FILES[1], slam.online_trajectory())
        return
    from iloco.odometry.rgbd import RgbdOdometry

    vo = RgbdOdometry(fallback="auto" if kind == "vo" else None)
    for event in src.events():
        vo.process(event)
    write_tum(out / FILES[0], vo.trajectory())


def run_bench_case(out: Path, source: str, options: dict, kind: str) -> dict:
    code = (
        "import json, sys; from pathlib import Path; sys.path.insert(1, sys.argv[1]);"
        "from bench_equivalence import bench_worker;"
        "bench_worker(Path(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4]), sys.argv[5])"
    )
    cmd = [sys.executable, "-c", code, str(ROOT / "bench"), str(out), source]
    cmd += [json.dumps(options), kind]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=out.parent)
    result = {"cmd": [source, kind, options], "rc": proc.returncode}
    result["wall_s"] = time.perf_counter() - t0
    if proc.returncode:
        result["stderr_tail"] = proc.stderr[-2000:]
    result["files"] = {name: sha256(out / name) for name in FILES if (out / name).exists()}
    return result


def cases(full: bool) -> list[tuple[str, str, str, list[str]]]:
    out = list(SIM_CASES) + (FULL_CASES if full else [])
    for folder, (modes, options) in SHARED_CASES.items():
        path = SHARED / folder
        if not path.exists():
            print(f"skip {folder}: {path} is absent")
            continue
        out += [(f"{folder}-{mode}", str(path), mode, options) for mode in modes]
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def numbers(path: Path) -> list[list[float]]:
    rows = (line.split() for line in path.read_text().splitlines() if not line.startswith("#"))
    return [[float(x) for x in row] for row in rows if row]


def largest_difference(a: Path, b: Path) -> float:
    """The largest difference of any number of two TUM files; inf when their shapes differ."""
    ra, rb = numbers(a), numbers(b)
    if len(ra) != len(rb) or any(len(x) != len(y) for x, y in zip(ra, rb, strict=True)):
        return float("inf")
    pairs = (zip(x, y, strict=True) for x, y in zip(ra, rb, strict=True))
    return max((abs(u - v) for row in pairs for u, v in row), default=0.0)


def run_case(out: Path, source: str, mode: str, options: list[str]) -> dict:
    cmd = [sys.executable, "-m", "iloco", "run", source, "--mode", mode, "--out", str(out)]
    for option in options:
        cmd += ["-o", option]
    t0 = time.perf_counter()
    # Not from the checkout: ``python -m`` puts the working folder first on the path, which
    # would shadow a PYTHONPATH pointing at another commit.
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=out.parent)
    result = {"cmd": cmd[1:], "rc": proc.returncode, "wall_s": time.perf_counter() - t0}
    if proc.returncode:
        result["stderr_tail"] = proc.stderr[-2000:]
    result["files"] = {name: sha256(out / name) for name in FILES if (out / name).exists()}
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--compare", type=Path, help="a manifest folder of an earlier run")
    ap.add_argument("--full", action="store_true", help="add the 60 s room loop (fused)")
    ap.add_argument("--benches", action="store_true", help="add bench_fused's and bench_vo's")
    ap.add_argument("--only", nargs="*", help="case names to run")
    args = ap.parse_args()
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    code = subprocess.run(
        [sys.executable, "-c", "import iloco; print(iloco.__file__)"],
        capture_output=True,
        text=True,
        cwd=args.out.parent,
        check=True,
    ).stdout.strip()
    print(f"code under test: {code}")
    # A run of some cases (--only) adds them to the folder's manifest.
    previous = args.out / "manifest.json"
    manifest: dict[str, dict] = json.loads(previous.read_text()) if previous.exists() else {}
    manifest["_code"] = {"files": {}, "path": code}
    for name, source, mode, options in cases(args.full):
        if args.only and name not in args.only:
            continue
        manifest[name] = run_case(args.out / name, source, mode, options)
        print(f"{name:32s} rc={manifest[name]['rc']} {manifest[name]['wall_s']:6.1f} s", flush=True)
    for name, source, options, kind in BENCH_CASES if args.benches else []:
        if args.only and name not in args.only:
            continue
        if not source.startswith("sim:") and not (SHARED / source).exists():
            print(f"skip {name}: {SHARED / source} is absent")
            continue
        manifest[name] = run_bench_case(args.out / name, source, options, kind)
        print(f"{name:32s} rc={manifest[name]['rc']} {manifest[name]['wall_s']:6.1f} s", flush=True)
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    if args.compare is None:
        return
    base = json.loads((args.compare / "manifest.json").read_text())
    worst = 0.0
    print(f"\n{'case':32s} {'file':24s} result")
    for name, result in manifest.items():
        if name.startswith("_") or (args.only and name not in args.only):
            continue
        if name not in base:
            print(f"{name:32s} {'':24s} not in the baseline")
            continue
        for file, digest in result["files"].items():
            before = base[name]["files"].get(file)
            if before == digest:
                verdict = "byte-identical"
            elif before is None:
                verdict = "new file"
            else:
                diff = largest_difference(args.compare / name / file, args.out / name / file)
                worst = max(worst, diff)
                verdict = f"differs by {diff:.3g}"
            print(f"{name:32s} {file:24s} {verdict}")
        missing = set(base[name]["files"]) - set(result["files"])
        for file in sorted(missing):
            print(f"{name:32s} {file:24s} missing now")
            worst = float("inf")
    print(f"\nlargest difference: {worst:.3g}")
    (args.out / "comparison.json").write_text(json.dumps({"largest_difference": worst}) + "\n")


if __name__ == "__main__":
    main()
