"""The dense map end to end on a short simulated session: ``iloco run --mesh`` against the
true surfaces, ``iloco mesh`` from the run folder with the reference's poses against ours, and
the follower that fuses the map again when a loop moves the keyframes."""

from __future__ import annotations

import importlib.util
import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from iloco.optional import MissingPart, require

try:  # the dense extra (Open3D) and its system libraries; without them, say what mends it
    require("dense", "the dense map's tests")
except MissingPart as err:
    pytest.skip(str(err), allow_module_level=True)

from iloco.cli import app
from iloco.config import DenseMapConfig
from iloco.eval.align import Alignment
from iloco.eval.mesh import mesh_difference
from iloco.keyframes import GraphMoved, KeyframeImages, KeyframeStore
from iloco.mapping.export import read_mesh
from iloco.mapping.keyframe_map import DenseFollower, fuse_keyframes
from iloco.types import Intrinsics, RgbdFrame

runner = CliRunner()
#: The saved-map tests' session (rendered once for both): fuses after its 4 s warm-up.
SESSION = dict(duration=9.0, timing="app", fps=15.0, colour_size=(480, 270), depth_size=(240, 135))


@pytest.fixture(scope="module")
def meshed(simulated, tmp_path_factory):
    session = simulated("room-loop", **SESSION)
    out = tmp_path_factory.mktemp("meshed")
    # With the viewer saving its recording: the live mesh is in it.
    viewer = [] if importlib.util.find_spec("rerun") is None else ["--viewer", f"rrd:{out}/run.rrd"]
    views = ["--nerfstudio", str(out / "kf-ns"), "--colmap", str(out / "kf-colmap")]
    args = ["run", str(session), "--out", str(out / "run"), "--mesh", *viewer, *views]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return out, result.output


def test_run_mesh_is_within_1_5_cm_of_the_true_surfaces_and_covers_90_percent(meshed) -> None:
    out, output = meshed
    assert "mesh:" in output and "from the true surfaces" in output
    dense = json.loads((out / "run" / "run.json").read_text())["dense"]
    assert read_mesh(out / "run" / "mesh.ply").triangles.shape[0] == dense["triangles"] > 10_000
    truth = dense["truth"]
    # The must-show bounds of the 60 s room loop hold on this short piece of it too.
    assert truth["accuracy"]["median_m"] <= 0.015
    assert truth["completeness"]["fraction"] >= 0.90
    # Rendered from the mesh, the depth agrees with the measured (noise 1-2 cm at 2-3 m).
    assert dense["depth_agreement"]["median_m"] < 0.02
    assert dense["voxel_m"] == 0.02 and dense["fused"] >= 3


def test_the_live_mesh_is_in_the_saved_viewer_recording(meshed) -> None:
    """The viewer's ``world/mesh``, read back from the ``.rrd``: the map at the end (the
    follower's, fused along the way and again where the poses moved, at the live voxel size)
    covers what the run's mesh covers."""
    pytest.importorskip("rerun", reason="rerun-sdk is the 'viewer' extra")
    from rerun.chunk import RrdReader

    out, _ = meshed
    logged = []
    for chunk in RrdReader(out / "run.rrd").stream():
        if chunk.entity_path == "/world/mesh":
            batch = chunk.to_record_batch()
            logged += [v for v in batch.column("Mesh3D:vertex_positions").to_pylist() if v]
    assert logged, "no mesh in the recording"
    final = np.array(logged[-1])
    ours = read_mesh(out / "run" / "mesh.ply")
    assert 0.05 * len(ours.vertices) < len(final) < len(ours.vertices)  # 5 cm voxels, not 2
    lo, hi = ours.extent()
    assert np.allclose(final.min(axis=0), lo, atol=0.1) and np.allclose(
        final.max(axis=0), hi, atol=0.1
    )


def test_iloco_mesh_with_the_reference_poses_agrees_with_ours(meshed) -> None:
    """The same frames posed by the reference (``--trajectory``) and by our trajectory: after
    our run's own alignment the two meshes differ by well under the 2 cm the real-data
    must-show allows."""
    out, _ = meshed
    run = out / "run"
    ours, theirs = out / "ours.glb", out / "reference.ply"
    result = runner.invoke(app, ["mesh", str(run), "--out", str(ours), "--decimate", "40000"])
    assert result.exit_code == 0, result.output
    assert "frames fused at 2 cm voxels" in result.output
    args = ["mesh", str(run), "--out", str(theirs), "--trajectory", str(run / "reference.tum")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    T = Alignment.from_dict(json.loads((run / "metrics.json").read_text())["alignment"]).matrix
    ours_mesh = read_mesh(ours)
    assert 30_000 < len(ours_mesh) <= 40_000  # decimated
    diff = mesh_difference(ours_mesh.transformed(T), read_mesh(theirs), samples=20_000)
    assert diff["median_m"] < 0.01


def test_the_report_shows_the_mesh_from_above_and_in_perspective(meshed) -> None:
    import base64

    import cv2

    out, _ = meshed
    result = runner.invoke(app, ["report", str(out / "run")])
    assert result.exit_code == 0, result.output
    page = (out / "run" / "report.html").read_text()
    assert "<h2>Dense map</h2>" in page and "true surface within 3 cm" in page
    for alt in ("the mesh from above", "the mesh"):
        prefix = f'<img alt="{alt}" src="data:image/png;base64,'
        start = page.index(prefix) + len(prefix)
        data = base64.b64decode(page[start : page.index('"', start)])
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        # A picture of something: not all background, not all one colour.
        assert image.shape == (480, 640, 3)
        assert 0.05 < np.mean(image.min(axis=2) < 250) < 0.98 and image.std() > 10


def test_the_run_exports_reproject_a_frame_into_the_next_within_2_px(meshed) -> None:
    """``iloco mesh --nerfstudio --colmap`` on the run (colour 480x270, depth 240x135): the
    first frame's depth, projected into the second with each export's own pose and camera,
    lands where the run's trajectory and the colour intrinsics put it."""
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap reads the COLMAP model back")
    import cv2

    from iloco.geometry import invert_pose, transform_points
    from iloco.mapping.export import CV_TO_GL

    out, _ = meshed
    ns, col = out / "ns", out / "colmap"
    args = ["mesh", str(out / "run"), "--out", str(out / "m.ply"), "--nerfstudio", str(ns)]
    result = runner.invoke(app, [*args, "--colmap", str(col)])
    assert result.exit_code == 0, result.output
    frames = json.loads((ns / "transforms.json").read_text())["frames"]
    assert len(frames) >= 3
    a, b = frames[0], frames[1]
    depth = cv2.imread(str(ns / a["depth_file_path"]), cv2.IMREAD_UNCHANGED)[::6, ::6] / 1000.0
    v, u = np.mgrid[0 : a["h"] : 6, 0 : a["w"] : 6]
    ok = depth > 0
    cam = np.stack(
        [(u[ok] - a["cx"]) / a["fl_x"], (v[ok] - a["cy"]) / a["fl_y"], np.ones(ok.sum())], 1
    )
    world = transform_points(np.array(a["transform_matrix"]) @ CV_TO_GL, cam * depth[ok][:, None])
    T_b = np.array(b["transform_matrix"]) @ CV_TO_GL
    in_b = transform_points(invert_pose(T_b), world)
    ns_px = np.stack(
        [
            b["fl_x"] * in_b[:, 0] / in_b[:, 2] + b["cx"],
            b["fl_y"] * in_b[:, 1] / in_b[:, 2] + b["cy"],
        ],
        1,
    )
    rec = pycolmap.Reconstruction(str(col / "sparse" / "0"))
    image = {im.name: im for im in rec.images.values()}[b["file_path"].split("/")[-1]]
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    col_px = rec.cameras[image.camera_id].img_from_cam(
        transform_points(np.vstack([pose.matrix(), [0, 0, 0, 1]]), world)
    )
    inside = (
        (ns_px[:, 0] >= 0) & (ns_px[:, 0] < b["w"]) & (ns_px[:, 1] >= 0) & (ns_px[:, 1] < b["h"])
    )
    assert inside.sum() > 50
    assert np.abs(col_px[inside] - ns_px[inside]).max() < 0.05  # the same camera in both
    # And the colour there is the same surface's: the two pictures agree where it lands.
    img_a = cv2.imread(str(ns / a["file_path"])).astype(float)
    img_b = cv2.imread(str(ns / b["file_path"])).astype(float)
    pa = np.stack([u[ok], v[ok]], 1)[inside]
    pb = np.round(ns_px[inside]).astype(int).clip(0, [b["w"] - 1, b["h"] - 1])
    diff = np.abs(img_a[pa[:, 1], pa[:, 0]] - img_b[pb[:, 1], pb[:, 0]]).mean()
    shuffled = np.abs(img_a[pa[:, 1], pa[:, 0]] - img_b[pb[::-1, 1], pb[::-1, 0]]).mean()
    assert diff < 0.6 * shuffled


def test_run_writes_its_keyframes_with_their_features_for_view_synthesis(meshed) -> None:
    """``iloco run --nerfstudio --colmap``: the keyframes' pictures and optimised poses, and in
    COLMAP their features as points whose projections are their keypoints (the working
    picture's pixels carried into the kept picture's)."""
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap reads the COLMAP model back")
    from iloco.geometry import transform_points

    out, output = meshed
    assert "keyframes for view synthesis" in output
    views = json.loads((out / "run" / "run.json").read_text())["views"]
    frames = json.loads((out / "kf-ns" / "transforms.json").read_text())["frames"]
    assert views["from"] == "keyframes" and len(frames) == views["views"] >= 3
    rec = pycolmap.Reconstruction(str(out / "kf-colmap" / "sparse" / "0"))
    assert len(rec.images) == views["views"]
    worst, seen = 0.0, 0
    for image in rec.images.values():
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        T = np.vstack([pose.matrix(), [0, 0, 0, 1]])
        camera = rec.cameras[image.camera_id]
        for p2d in image.points2D:
            if not p2d.has_point3D():
                continue
            xyz = rec.points3D[p2d.point3D_id].xyz
            uv = camera.img_from_cam(transform_points(T, xyz[None]))[0]
            worst, seen = max(worst, float(np.abs(uv - p2d.xy).max())), seen + 1
    assert seen > 100 and worst < 0.01


def test_iloco_mesh_refuses_a_folder_that_is_not_a_run(tmp_path) -> None:
    result = runner.invoke(app, ["mesh", str(tmp_path), "--out", str(tmp_path / "m.ply")])
    assert result.exit_code != 0 and "not a run folder" in result.output
    result = runner.invoke(app, ["mesh", str(tmp_path), "--out", str(tmp_path / "m.stl")])
    assert result.exit_code != 0 and ".ply" in result.output


K = Intrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)


def _wall(t: float) -> RgbdFrame:
    depth = np.full((K.height, K.width), 1.5, np.float32)
    return RgbdFrame(t, K, None, depth, np.full(depth.shape, 2, np.uint8))


@pytest.mark.parametrize("executor", ["process", "inline"])
def test_the_follower_fuses_new_keyframes_and_fuses_again_after_a_loop(tmp_path, executor):
    """A real keyframe store (pictures on disk) whose graph a "loop" moves 20 cm: the map,
    on its worker process (or inline), follows; a move under half a voxel costs no refusion."""
    shift = {"z": 0.0}

    def pose_of(index: int):
        T = np.eye(4)
        T[2, 3] = shift["z"]
        return T

    store = KeyframeStore(pose_of, KeyframeImages(tmp_path / "pictures"))
    config = DenseMapConfig(voxel_m=0.03, colour=False, update_period_s=60, live_executor=executor)
    updates: list[int] = []
    niceness = os.nice(0)
    follower = DenseFollower(store, config, on_update=lambda mesh, cost: updates.append(len(mesh)))
    try:
        for i in range(3):
            store.add(i, float(i), float(i), np.eye(4), frame=_wall(float(i)))
        store.images.flush()
        assert follower.step(wait=True) and follower.cost.fused == 3
        assert len(follower.cost.integrate_s) == 3 and updates and updates[-1] > 100
        before = follower.mesh
        shift["z"] = 0.005  # under half a voxel: no refusion
        store.graph_moved(GraphMoved(2, 1, 0.005))
        follower.step(wait=True)
        assert follower.cost.refusions == 0
        shift["z"] = -0.2
        store.graph_moved(GraphMoved(2, 1, 0.2))
        after = follower.final()
        assert follower.cost.refusions == 1
        assert np.median(before.vertices[:, 2]) == pytest.approx(1.5, abs=0.01)
        assert np.median(after.vertices[:, 2]) == pytest.approx(1.3, abs=0.01)
        # Not following the loop: the keyframes at their poses as made (the doubled walls).
        online, _ = fuse_keyframes(store, DenseMapConfig(voxel_m=0.03, colour=False), online=True)
        assert os.nice(0) == niceness  # only the worker's own process is niced
        assert np.median(online.mesh().vertices[:, 2]) == pytest.approx(1.5, abs=0.01)
    finally:
        follower.close()
        store.close()


def test_the_follower_shows_the_map_in_the_frame_its_poses_are_given_in(tmp_path) -> None:
    """A session found in a saved map: the live map follows ``pose_of`` (the map's frame),
    and a change of that frame (found later) is fused again without a "graph moved" event."""
    store = KeyframeStore(lambda index: np.eye(4), KeyframeImages(tmp_path / "pictures"))
    frame = {"T": np.eye(4)}
    config = DenseMapConfig(voxel_m=0.03, colour=False, update_period_s=60, live_executor="inline")
    follower = DenseFollower(store, config, pose_of=lambda i: frame["T"] @ store.pose(i))
    try:
        for i in range(3):
            store.add(i, float(i), float(i), np.eye(4), frame=_wall(float(i)))
        store.images.flush()
        follower.step(wait=True)
        assert np.median(follower.mesh.vertices[:, 2]) == pytest.approx(1.5, abs=0.01)
        frame["T"] = np.eye(4)
        frame["T"][2, 3] = 0.3  # found in the map: its frame is 30 cm further along z
        assert np.median(follower.final().vertices[:, 2]) == pytest.approx(1.8, abs=0.01)
        assert follower.cost.refusions == 1
    finally:
        follower.close()
        store.close()
