"""The dense map (TSDF of the keyframes' depth) against the truth, with loops, and on real data.

Each simulator row is one ``iloco run --mesh`` (a subprocess, as a user runs it), app stamps,
the default voxel (2 cm), scored from its ``run.json`` ``dense``:

- **room**: the 60 s room loop; **loops**: the 120 s two-lap room loop with loops on, whose
  mesh is built from the poses after the last correction; beside it the same keyframes fused
  at their poses as made (``truth_without_following``: what not following the loops gives).
- accuracy: median distance of the mesh's vertices from the true surfaces (the mesh moved by
  the run's own SE(3) alignment to the truth); completeness: the share of the true surface
  the keyframes saw (noise-free, within 4 m) that lies within 3 cm of the mesh; agreement:
  median |depth rendered from the mesh - depth measured| over 40 keyframes.
- cost: time per integrated keyframe, extraction, memory of the voxel blocks per cubic metre
  of the mesh's bounding box.

**stray**, **head**: the real 16 s Stray walk (depth only: the fused mode's depth ICP front
end) and the 3D Scanner head walk (no IMU: the VO alone, so its mesh comes from the run's
trajectory and the source's frames): ``iloco run --mesh``, then the mesh made twice over the
same frames, posed by our trajectory and by ARKit's (``--trajectory reference.tum``); ours
moved by the run's SE(3) alignment to ARKit's on all poses; the median distance of points
sampled on ours to the ARKit mesh's surface, and each mesh's agreement with the depth.

    python bench/bench_dense.py                       # room and loops seeds 0-2, stray, head
    python bench/bench_dense.py --cases room --seeds 0

Writes ``bench/results/dense.json``; run folders go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.eval.align import Alignment
from iloco.mapping.export import read_mesh
from iloco.report import load_run, mesh_in_reference_frame

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
#: case -> duration (s)
SIM_CASES = {"room": 60.0, "loops": 120.0}


def _iloco(*args: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "iloco", *args], check=True, capture_output=True)
    return time.perf_counter() - t0


def run_sim(case: str, seed: int, out: Path) -> dict:
    folder = out / f"{case}-seed{seed}"
    wall = _iloco(
        "run", "sim:room-loop", "--out", str(folder), "--mesh",
        "-o", f"duration={SIM_CASES[case]}", "-o", f"seed={seed}", "-o", "timing=app",
    )  # fmt: skip
    run = json.loads((folder / "run.json").read_text())
    metrics = json.loads((folder / "metrics.json").read_text())
    dense = run["dense"]
    # Memory per cubic metre of the room as mapped (its box in the truth's frame).
    mesh, up = mesh_in_reference_frame(load_run(folder), read_mesh(folder / "mesh.ply"))
    box = mesh.box_size(up)
    dense["box_m"] = list(box)
    dense["memory_bytes_per_m3_box"] = dense["memory_bytes"] / float(np.prod(box))
    row = {
        "case": case, "seed": seed, "wall_s": wall,
        "ate_cm": 100 * metrics["ate"]["rmse"],
        "loops": run["fused"]["loops"]["accepted"],
        "dense": {k: v for k, v in dense.items() if k != "mesh"},
    }  # fmt: skip
    return row


#: case -> the real recording in ../shared/data
REAL_CASES = {"stray": "iphone-stray-16s", "head": "iphone-3dscanner-head"}


def run_real(case: str, out: Path) -> dict:
    from iloco.eval.mesh import mesh_difference

    source = SHARED / REAL_CASES[case]
    if not source.exists():
        return {"case": case, "skipped": f"{source} not found"}
    from iloco.mapping.export import write_mesh
    from iloco.mapping.from_run import mesh_from_run

    folder = out / case
    wall = _iloco("run", str(source), "--out", str(folder), "--mesh")
    ours = mesh_from_run(folder)
    arkit = mesh_from_run(folder, trajectory=folder / "reference.tum")
    write_mesh(folder / "mesh-ours.ply", ours.mesh)
    write_mesh(folder / "mesh-arkit.ply", arkit.mesh)
    metrics = json.loads((folder / "metrics.json").read_text())
    T = Alignment.from_dict(metrics["alignment"]).matrix
    diff = mesh_difference(ours.mesh.transformed(T), arkit.mesh)
    dense = json.loads((folder / "run.json").read_text())["dense"]
    return {
        "case": case, "seed": None, "wall_s": wall,
        "ate_cm": 100 * metrics["ate"]["rmse"],
        "frames_fused": ours.frames,
        "ours_vs_arkit": diff,
        "agreement_ours": ours.depth_agreement,
        "agreement_arkit": arkit.depth_agreement,
        "dense": {k: v for k, v in dense.items() if k != "mesh"},
    }  # fmt: skip


def write_pictures(folder: Path) -> list[Path]:
    """The room's mesh from above and in perspective (in the truth's frame), for the docs."""
    from iloco.mapping.render import png_bytes, render

    mesh, up = mesh_in_reference_frame(load_run(folder), read_mesh(folder / "mesh.ply"))
    out = []
    for view in ("top", "perspective"):
        path = ROOT / "docs" / "images" / f"dense-room-{view}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(png_bytes(render(mesh, view, up)))
        out.append(path)
    return out


def _cm(value) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="room,loops,stray,head")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (accuracy only)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "dense-runs")
    args = parser.parse_args()
    cases = args.cases.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs = [(c, s) for c in cases if c in SIM_CASES for s in seeds]
    started = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(lambda cs: run_sim(cs[0], cs[1], args.out), jobs))
    for case in REAL_CASES:
        if case in cases:
            rows.append(run_real(case, args.out))
    if ("room", 0) in jobs:
        for path in write_pictures(args.out / "room-seed0"):
            print(f"wrote {path}")
    table = Table(title="dense map (2 cm voxels unless said)")
    for col in (
        "case", "seed", "ATE cm", "loops", "accuracy cm", "complete %", "not following: acc cm / %",
        "agreement cm", "ms/kf", "extract s", "MB/m3", "ours vs ARKit cm",
    ):  # fmt: skip
        table.add_column(col)
    for r in rows:
        if "skipped" in r:
            table.add_row(r["case"], "-", f"skipped: {r['skipped']}")
            continue
        d = r["dense"]
        truth = d.get("truth", {})
        acc = truth.get("accuracy", {}).get("median_m")
        comp = truth.get("completeness", {}).get("fraction")
        un = d.get("truth_without_following")
        unf = "-"
        if un and "accuracy" in un:
            unf = f"{_cm(un['accuracy']['median_m'])} / {100 * un['completeness']['fraction']:.1f}"
        per_m3 = d.get("memory_bytes_per_m3_box", d.get("memory_bytes_per_m3"))
        per_kf = d.get("integrate_ms_median", d.get("integrate_ms_mean"))  # mean: no keyframes
        table.add_row(
            r["case"], str(r.get("seed")), f"{r['ate_cm']:.2f}", str(r.get("loops", "-")),
            _cm(acc), "-" if comp is None else f"{100 * comp:.1f}", unf,
            _cm(d["depth_agreement"]["median_m"]), f"{per_kf:.1f}",
            f"{d['extract_s']:.2f}", "-" if per_m3 is None else f"{per_m3 / 1e6:.2f}",
            _cm(r.get("ours_vs_arkit", {}).get("median_m")),
        )  # fmt: skip
    Console().print(table)
    result = {
        "bench": "dense",
        "iloco": __version__,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "wall_s": time.perf_counter() - started,
        "rows": rows,
    }
    path = ROOT / "bench" / "results" / "dense.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
