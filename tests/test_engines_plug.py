"""MJX and MuJoCo C run the same plug episodes: poses, outcomes, edges, record layout.

The tiny plug set of the data tests (seen/A/2s: small>rectangular succeeds,
rectangular>small jams) runs on both engines with the same seeds, so configuration,
placement and operator noise are identical; only the physics differs (float32 MJX vs
float64 MuJoCo C, the same MJCF and solver settings).

Tolerance over the grasp and lift: 5 mm on every charger and on the tool. Both are
closed-loop (the operator re-targets from each engine's own poses), so differences do
not compound the way an open-loop replay's would; measured gaps are printed on failure.
"""

from __future__ import annotations

import numpy as np
import pytest
from engine_pairs import assert_same_edges, assert_same_layout, max_position_gap, pair

from vinejax.envs import plug, robot

pytestmark = pytest.mark.timeout(1500)
GRASP_TOL = 0.005  # m


@pytest.fixture(scope="module")
def plug_pair():
    return pair(plug, 2, ("seen/A/2s",), hidden=plug.NOMINAL_HIDDEN)


def test_c_tracks_mjx_over_the_first_grasp_and_lift(plug_pair):
    for e in range(len(plug_pair.schedule)):
        keys = plug_pair.c.seg.keyframe[e]
        lift_end = int(keys[1]) + 16  # the lift (0.8 s) after the fingers close
        gap = max_position_gap(
            plug.unpack_obs, plug_pair.mjx.traj.obs[e], plug_pair.c.traj.obs[e], lift_end, [0, 1, 2]
        )
        tool = np.asarray(robot.tool_position(plug_pair.mjx.traj.obs[e, :lift_end]))
        tool_c = np.asarray(robot.tool_position(plug_pair.c.traj.obs[e, :lift_end]))
        tool_gap = float(np.max(np.linalg.norm(tool - tool_c, axis=-1)))
        assert gap < GRASP_TOL and tool_gap < GRASP_TOL, (e, gap, tool_gap)


def test_every_episode_has_the_same_outcome_on_both_engines(plug_pair):
    m, c = plug_pair.mjx.outcome, plug_pair.c.outcome
    np.testing.assert_array_equal(m.success, c.success)
    np.testing.assert_array_equal(m.failure, c.failure)
    np.testing.assert_array_equal(m.failure_cause, c.failure_cause)
    assert m.success.any() and (~m.success).any()  # the set has both outcomes


def test_every_segmented_edge_agrees_between_engines(plug_pair):
    assert_same_edges(plug_pair)


def test_records_have_identical_keys_dtypes_and_shapes(plug_pair):
    assert_same_layout(plug_pair)
