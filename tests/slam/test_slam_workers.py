"""The Slam's back-end work on workers (iloco.workers): the pose graph in a child process
ends where the serial order ends, its solutions reach what sinks read while the session
runs, and run.json says when they were applied."""

from dataclasses import replace

import numpy as np
import pytest

from iloco.config import SlamConfig, WorkersConfig
from iloco.recording import SessionReader
from iloco.slam import Slam


def _run(path, workers: WorkersConfig, live: bool = False, local_ba: bool = False):
    """A fused run; the VO's local map off unless asked: live, its corrections land when
    they are in, so the front end's poses (which these tests hold the graph's to) vary."""
    reader = SessionReader(path)
    metadata = {**reader.metadata, "live": True} if live else reader.metadata
    cfg = SlamConfig(workers=workers)
    cfg = cfg.model_copy(update={"vo": replace(cfg.vo, local_ba=local_ba)})
    slam = Slam(cfg, metadata=metadata)
    solutions_seen = set()
    for event in reader.events():
        slam.process(event)
        solutions_seen.add(slam.graph.solution_of)
    trajectory = slam.final_trajectory()
    assert slam.graph.worker._process is None  # released at the end: no process held
    keyframe_poses = [slam.keyframes.pose(k.index) for k in slam.keyframes]
    summary = slam.summary()
    slam.close()
    return trajectory, keyframe_poses, summary, solutions_seen


@pytest.fixture(scope="module")
def session(simulated):
    return simulated("room-loop", duration=10.0, timing="app")  # shared with other tests


@pytest.fixture(scope="module")
def serial(session):
    return _run(session, WorkersConfig(pose_graph="inline"))


@pytest.mark.parametrize("live", [False, True], ids=["deterministic", "asap (live)"])
def test_the_pose_graph_in_a_process_gives_the_serial_outputs(session, serial, live):
    trajectory, poses, summary, seen = _run(session, WorkersConfig(pose_graph="process"), live)
    ref_trajectory, ref_poses, _, _ = serial
    np.testing.assert_array_equal(trajectory.poses, ref_trajectory.poses)
    np.testing.assert_array_equal(trajectory.timestamps, ref_trajectory.timestamps)
    for a, b in zip(poses, ref_poses, strict=True):
        np.testing.assert_array_equal(a, b)
    stats = summary["workers"]["pose_graph"]
    assert stats["executor"] == "process" and stats["apply"] == (
        "asap" if live else "deterministic"
    )
    assert stats["results"] >= 2 and not stats["failures"]
    # Solutions were applied while the session ran, not only at its end.
    assert seen - {-1}


def test_the_local_map_in_a_process_gives_the_serial_outputs(session):
    """The VO's local map on a child process, applied two keyframes late, gives the run
    its serial order gives (every result waited for at its keyframe), and it did work:
    keyframes adjusted, constraints in the graph."""
    inline = WorkersConfig(pose_graph="inline", local_map="inline")
    ref_trajectory, _, ref_summary, _ = _run(session, inline, local_ba=True)
    trajectory, _, summary, _ = _run(session, WorkersConfig(), local_ba=True)
    np.testing.assert_array_equal(trajectory.poses, ref_trajectory.poses)
    local = summary["local_map"]
    assert local["worker"]["executor"] == "process" and not local["worker"]["failures"]
    assert local["keyframes"] >= 10 and local["mean_matched"] > 50
    assert summary["pose_graph_constraints"] >= 5
    assert ref_summary["local_map"]["keyframes"] == local["keyframes"]


def test_deterministic_solutions_come_two_keyframes_late(session):
    reader = SessionReader(session)
    slam = Slam(SlamConfig(workers=WorkersConfig(pose_graph="thread")), metadata=reader.metadata)
    lags = []
    for event in reader.events():
        slam.process(event)
        if slam.fusing and slam.graph.solution_of >= 0:
            lags.append(slam.fusion.latest.index - slam.graph.solution_of)
    slam.close()
    # Each solution is applied two keyframes after the one it was asked at, never sooner.
    assert lags and min(lags) == 2


def test_a_slam_used_as_a_context_manager_is_closed(session):
    reader = SessionReader(session)
    with Slam(metadata=reader.metadata) as slam:
        for event in reader.events():
            slam.process(event)
            if slam.fusing and slam.graph.worker._process is not None:
                break  # the pose graph's process is running
        proc = slam.graph.worker._process.proc
    assert proc.poll() is not None  # stopped with the block
