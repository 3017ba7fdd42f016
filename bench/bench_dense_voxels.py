"""What the voxel size buys and costs: one finished run's depth fused at several voxel sizes,
one at a time, the same frames (``iloco mesh``'s choice along the run's trajectory).

Per voxel: integration time per frame, extraction time, memory of the voxel blocks, triangles,
agreement with the depth, and, on a simulated run, the mesh's accuracy against the true
surfaces and its completeness (the run's own SE(3) alignment to the truth, as ``iloco run
--mesh`` measures them).

    python bench/bench_dense.py --cases room --seeds 0          # makes the run folder
    python bench/bench_dense_voxels.py bench/results/dense-runs/room-seed0 --voxels 0.01,0.02

Writes ``bench/results/dense_voxels.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from iloco.config import load_config
from iloco.eval import evaluate
from iloco.mapping.from_run import mesh_from_run
from iloco.mapping.outputs import against_truth
from iloco.run import up_axis
from iloco.run_files import RunFiles
from iloco.trajectory_io import read_tum

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder of iloco run")
    parser.add_argument("--voxels", default="0.01,0.02,0.03,0.05", help="voxel edges (m)")
    args = parser.parse_args()
    files = RunFiles(args.run)
    summary = json.loads(files.summary.read_text())
    metadata = summary.get("source_metadata") or {}
    evaluation = None
    if files.reference.is_file():
        reference, trajectory = read_tum(files.reference), read_tum(files.trajectory)
        evaluation = evaluate(reference, trajectory, up=up_axis(metadata))
    base = load_config(files.config).dense
    rows = []
    for voxel in (float(v) for v in args.voxels.split(",")):
        config = base.model_copy(update={"voxel_m": voxel})
        made = mesh_from_run(args.run, config=config)
        row = {
            "voxel_m": voxel, "frames": made.frames,
            "integrate_ms_per_frame": 1e3 * made.integrate_s / made.frames,
            "extract_s": made.extract_s, "triangles": len(made.mesh),
            "memory_bytes": made.dense.volume.memory_bytes(),
            "depth_agreement_m": made.depth_agreement.get("median_m"),
        }  # fmt: skip
        if evaluation is not None:
            truth = against_truth(made.mesh, made.dense, made.times, metadata, evaluation)
            if "accuracy" in truth:
                row["accuracy_m"] = truth["accuracy"]["median_m"]
                row["completeness"] = truth["completeness"]["fraction"]
        rows.append(row)
        print(f"voxel {100 * voxel:g} cm done")
    table = Table(title=f"dense map by voxel size: {args.run}")
    for col in ("voxel cm", "ms/frame", "extract s", "MB", "triangles", "agreement cm",
                "from truth cm", "complete %"):  # fmt: skip
        table.add_column(col)
    for r in rows:
        acc, comp = r.get("accuracy_m"), r.get("completeness")
        table.add_row(
            f"{100 * r['voxel_m']:g}", f"{r['integrate_ms_per_frame']:.1f}",
            f"{r['extract_s']:.2f}", f"{r['memory_bytes'] / 1e6:.0f}", f"{r['triangles']:,}",
            f"{100 * r['depth_agreement_m']:.2f}",
            "-" if acc is None else f"{100 * acc:.2f}",
            "-" if comp is None else f"{100 * comp:.1f}",
        )  # fmt: skip
    Console().print(table)
    result = {
        "bench": "dense_voxels", "run": str(args.run), "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "load_average": os.getloadavg(), "rows": rows,
    }  # fmt: skip
    path = ROOT / "bench" / "results" / "dense_voxels.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
