"""Loop closing wired through the Slam: two quick laps of the simulated room (no pauses, so
the second lap starts after ~23 s), with colour and from depth alone, scored against the
simulator's truth; and a wrong loop forced into the graph."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.config import SlamConfig
from iloco.eval import evaluate
from iloco.eval.loops import read_truth, score_loops
from iloco.geometry import make_pose, so3_exp
from iloco.recording import SessionReader
from iloco.slam import Slam
from iloco.sources.without_colour import WithoutColour

#: Two laps at a reduced size and rate: what CI can afford (the full-size 120 s sessions
#: are in bench/bench_loops.py).
SESSION = dict(
    duration=52.0, timing="app", lap_time=0.0, fps=15.0, colour_size=(480, 270),
    depth_size=(240, 135),
)  # fmt: skip


def _run(source, loops: bool = True) -> Slam:
    config = SlamConfig()
    config = config.model_copy(update={"loops": config.loops.model_copy(update={"enabled": loops})})
    slam = Slam(config, metadata=source.metadata)
    for event in source.events():
        slam.process(event)
    slam.finish()
    return slam


def _ate(source, slam: Slam) -> float:
    return evaluate(source.reference(), slam.final_trajectory()).as_dict()["ate"]["rmse"]


@pytest.fixture(scope="module")
def session(simulated):
    return SessionReader(simulated("room-loop", **SESSION))


@pytest.fixture(scope="module")
def visual(session):
    slam = _run(session)
    yield slam
    slam.close()


def _score(source, slam: Slam):
    report = slam.summary()["loops"]
    truth, views = read_truth(source, keyframe_stamps=report["keyframe_stamps"])
    return report, score_loops(report["events"], truth, views.episodes())


def test_the_second_lap_closes_loops_that_are_all_true(session, visual) -> None:
    """Every accepted loop within 10 cm and 5 deg of the truth's relative pose, the revisit
    found, and the run.json record complete."""
    report, score = _score(session, visual)
    assert score.episodes == 1 and score.recall == 1.0
    assert score.accepted >= 5 and score.false == 0 and score.precision == 1.0
    event = report["events"][0]
    assert event["method"] == "visual" and event["inliers"] >= 30
    assert event["t_query"] - event["t_match"] >= SlamConfig().loops.min_age_s
    assert np.asarray(event["T_match_from_query"]).shape == (4, 4)
    assert report["graph_moved"] >= 1 and len(visual.keyframes.moves) == report["graph_moved"]


def test_loops_do_not_worsen_the_trajectory_and_reach_the_online_pose(session, visual) -> None:
    """Measured (2026-12-25): ATE 8.4 mm with loops (24 of them, none false), 8.6 without:
    the local map already joins the laps; the online pose carries the map-from-odometry
    correction once the graph moved."""
    ate = _ate(session, visual)
    plain = _run(session, loops=False)
    try:
        ate_plain = _ate(session, plain)
    finally:
        plain.close()
    assert ate <= 0.012 and ate <= ate_plain + 0.001, (ate, ate_plain)
    T_fix = visual.log.T_map_from_odom
    assert not np.allclose(T_fix, np.eye(4))


def test_a_wrong_loop_forced_into_the_graph_barely_moves_it(session, visual) -> None:
    """1 m and 30 deg off, given the loop gates' own covariance floor and kernel: the robust
    kernel and the removal after the optimisation keep the ATE within 1 cm."""
    before = _ate(session, visual)
    last = len(visual.keyframes) - 1
    wrong = make_pose(so3_exp([0.0, 0.0, np.radians(30.0)]), [1.0, 0.0, 0.0])
    sm, sdeg = visual.config.loops.sigma_floor
    cov = np.diag([np.radians(sdeg) ** 2] * 3 + [sm**2] * 3)
    visual.add_loop(last // 2, last, wrong, cov, kernel="cauchy")
    after = _ate(session, visual)
    assert after - before < 0.01, (before, after)
    assert any(i == last // 2 and j == last for i, j, _ in visual.graph.removed_loops)


def test_loops_are_found_from_depth_alone(session) -> None:
    """Colour dropped: the depth front end, loops from density images of the depth and
    nearby loops that follow the revisit; measured (2026-12-25): ATE 10.0 mm with 18 loops
    (8 of them followed, none false) against 49.1 without (11.2 mm with 12 loops before
    the nearby loops)."""
    source = WithoutColour(session)
    slam = _run(source)
    try:
        report, score = _score(source, slam)
        ate = _ate(source, slam)
    finally:
        slam.close()
    plain = _run(source, loops=False)
    try:
        ate_plain = _ate(source, plain)
    finally:
        plain.close()
    assert score.accepted >= 1 and score.false == 0 and score.recall == 1.0
    assert {e["method"] for e in report["events"]} == {"depth"}
    assert report["closer"]["followed"] >= 1
    assert ate <= 0.5 * ate_plain, (ate, ate_plain)
