"""D-optimal pose planning."""

from __future__ import annotations

import numpy as np
from conftest import make_twin, teach_poses

from uscald.planning import PlanSettings, _candidates_around, information_log_det, plan_poses


def test_plan_beats_random_and_stays_inside(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    twin = make_twin(robot, block, mount, 2, "none", errors="none", offsets_deg=np.zeros(6))
    taught = [twin.observe(twin.teach(q, f), f) for q, f in teach_poses(cell)]
    settings = PlanSettings(n_poses=24, seed=4)
    plan = plan_poses(robot, mount, block, taught, settings)
    assert len(plan.poses) == 24
    for p in plan.poses:
        robot.check_limits(p.joints_deg)
        assert abs(np.cos(np.radians(p.joints_deg[4]))) >= 0.25
    counts = np.bincount([p.face for p in plan.poses], minlength=3)
    assert (counts + 1 >= settings.min_per_face).all()  # taught pose counts too
    # Random subsets of the same candidates, same size: the plan is better than all.
    rng = np.random.default_rng(0)
    cands = []
    for t in taught:
        cands += _candidates_around(robot, mount, block, t, settings, np.random.default_rng(4),
                                    np.zeros(6))
    fixed = [type(plan.poses[0])(t.joints_deg, t.face, t.water_path_mm, True) for t in taught]
    # On the criterion the plan maximises (Ds: the offsets', nuisance estimated).
    planned = information_log_det(robot, mount, block, fixed + plan.poses, criterion="Ds")
    for _ in range(20):
        pick = [cands[i] for i in rng.choice(len(cands), 24, replace=False)]
        assert information_log_det(robot, mount, block, fixed + pick, criterion="Ds") < planned
    # And every planned pose finds its echo on a twin with no offsets.
    for p in plan.poses:
        twin.observe(p.joints_deg, p.face)
