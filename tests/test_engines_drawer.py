"""MJX and MuJoCo C run the same drawer episodes: poses, outcomes, edges, record layout.

The tiny drawer set of the data tests (seen/A/box/spam: pick, push and leave) on both
engines with the same seeds. Over the first pick (the distractor box, or the target for
Leave) every object stays within 5 mm between engines, and the drawer within 3 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from engine_pairs import assert_same_edges, assert_same_layout, max_position_gap, pair

from vinejax.envs import drawer

pytestmark = pytest.mark.timeout(1500)
GRASP_TOL, DRAWER_TOL = 0.005, 0.003  # m


# hidden variation away from the knife edges the graded paths are built on (a 64 mm box, not
# the 68-72 mm that makes a pick awkward): float32 MJX and float64 C may tip an episode there
CLEAR = {"box_half_width": (0.032, 0.032), "tilt_deg": (2.5, 2.5), "distractor_shift": (0.0, 0.0)}


@pytest.fixture(scope="module")
def drawer_pair():
    return pair(drawer, 3, ("seen/A/box/spam",), hidden=CLEAR)


def test_c_tracks_mjx_over_the_first_pick(drawer_pair):
    for e in range(len(drawer_pair.schedule)):
        lift_end = int(drawer_pair.c.seg.keyframe[e][1]) + 16
        m, c = drawer_pair.mjx.traj.obs[e], drawer_pair.c.traj.obs[e]
        gap = max_position_gap(drawer.unpack_obs, m, c, lift_end, [0, 1])
        opening = np.abs(
            drawer.unpack_obs(m[:lift_end])["opening"] - drawer.unpack_obs(c[:lift_end])["opening"]
        )
        assert gap < GRASP_TOL and opening.max() < DRAWER_TOL, (e, gap, opening.max())


def test_every_episode_has_the_same_outcome_on_both_engines(drawer_pair):
    """Success and failure agree. The cause of Leave's failure may not: with the target
    resting on the box, the closing push either stalls against it (drawer blocked) or
    shoves it until the drawer shuts without it packed (shut out); which one happens turns
    on millimetres, and it is not the same on both engines for this seed."""
    m, c = drawer_pair.mjx.outcome, drawer_pair.c.outcome
    np.testing.assert_array_equal(m.success, c.success)
    np.testing.assert_array_equal(m.failure, c.failure)
    leave = drawer_pair.schedule.paths.index("box/leave")
    others = drawer_pair.schedule.path_ids != leave
    np.testing.assert_array_equal(m.failure_cause[others], c.failure_cause[others])
    cause = list(drawer.FAILURE_CAUSES)
    closing = [cause.index("drawer_blocked"), cause.index("closed_without_target")]
    for o in (m, c):  # Leave fails at the close, never off the table
        assert np.all(o.failure_cause[~others][:, closing].any(-1))


def test_every_segmented_edge_agrees_between_engines(drawer_pair):
    assert_same_edges(drawer_pair)


def test_records_have_identical_keys_dtypes_and_shapes(drawer_pair):
    assert_same_layout(drawer_pair)
