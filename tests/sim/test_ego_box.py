"""The closed loop scores the test vehicle with its own recorded box (any vehicle can be the
ego); without one, nuPlan's car."""
import dataclasses

import numpy as np

from dtpp_jax.sim.metrics import drivable_area_compliance, no_ego_at_fault_collisions
from dtpp_jax.sim.metrics.ego_geometry import ego_boxes
from rollout_builders import VEHICLE, make_rollout, object_track, straight_ego


def test_recorded_box_replaces_nuplans_car():
    # A 1.7 m wide car drives 1 m right of its lane's centre: its right side is 0.1 m beyond
    # the 1.75 m half width (allowed: < 0.3 m); nuPlan's 2.297 m car pokes 0.40 m out.
    base = make_rollout(straight_ego(y=-1.0))
    small = dataclasses.replace(base, ego_size=np.array([4.2, 1.7], np.float32))
    np.testing.assert_allclose(np.asarray(ego_boxes(base))[0, 3:], [5.176, 2.297], atol=1e-6)
    np.testing.assert_allclose(np.asarray(ego_boxes(small))[0, 3:], [4.2, 1.7], atol=1e-6)
    assert float(drivable_area_compliance(base).value) == 0.0
    assert float(drivable_area_compliance(small).value) == 1.0


def test_short_box_misses_what_the_long_one_hits():
    # A stopped car whose rear is 3.5 m ahead of the ego's rear axle: the 5.176 m box (front
    # at 1.461 + 2.588 m) overlaps it, a 3.0 m box (front at 2.961 m) does not.
    parked = object_track(x=3.5 + 2.25, y=0.0)
    ego = straight_ego(v=0.0)
    ego[:, 3] = 0.1  # creeping: at-fault rules apply (ego speed above 0.05 m/s)
    long = make_rollout(ego, objects=[parked], types=[VEHICLE])
    short = dataclasses.replace(long, ego_size=np.array([3.0, 1.8], np.float32))
    assert float(no_ego_at_fault_collisions(long).value) == 0.0
    assert float(no_ego_at_fault_collisions(short).value) == 1.0
