"""MJX and MuJoCo C run the same drawer episodes: poses, outcomes, edges, record layout.

The tiny drawer set of the data tests (seen/A/box/spam: pick, push and leave) on both
engines with the same seeds, its hidden variation fixed away from the knife edges the
graded paths are built on (`CLEAR`): float32 MJX and float64 C may tip an episode there,
which is what makes those paths graded, so an episode-by-episode comparison is made
where the physics is not on a knife edge (the rates are compared in bench/path_rates.py).

Over the first grasp and lift of an episode that begins with a pick every object stays
within 5 mm between engines, and the drawer within 3 mm (measured: 0.7 mm). A pushed box
slides under stick-slip friction, which parts the engines more than a grasp does: while
it slides one engine's box runs up to 16 mm ahead, and where it comes to rest the boxes
lie 4.3 mm apart and the drawers (which the push shoves in) 3.1 mm (measured). Where the
push leaves them is held to 10 mm. Those millimetres depend on the CPU's code generation
for float32 MJX: 5.3 mm and 3.0 mm with XLA:CPU held to SSE4.2 (`--xla_cpu_max_isa`).
"""

from __future__ import annotations

import numpy as np
import pytest
from engine_pairs import assert_same_edges, assert_same_layout, pair

from vinejax.envs import drawer

pytestmark = pytest.mark.timeout(1500)
GRASP_TOL, DRAWER_TOL, SLIDE_TOL = 0.005, 0.003, 0.010  # m

# a 64 mm box (68-72 mm makes a pick awkward), the MJCF's droop, the box at one side
CLEAR = {"box_half_width": (0.032, 0.032), "tilt_deg": (2.5, 2.5), "distractor_shift": (1.0, 1.0)}


@pytest.fixture(scope="module")
def drawer_pair():
    return pair(drawer, 3, ("seen/A/box/spam",), hidden=CLEAR)


def _gaps(p, e: int, frames: slice) -> tuple[float, float]:
    """(largest object gap, largest drawer-opening gap) over some frames of an episode."""
    m, c = (drawer.unpack_obs(r.traj.obs[e][frames]) for r in (p.mjx, p.c))
    gap = np.linalg.norm(np.asarray(m["pos"] - c["pos"])[:, :2], axis=-1).max()
    return float(gap), float(np.abs(m["opening"] - c["opening"]).max())


def test_c_tracks_mjx_over_the_first_pick_and_after_a_push(drawer_pair):
    verbs = np.asarray(drawer_pair.c.seg.edge)[:, 0, 0]
    assert set(verbs) == {drawer.PICK, drawer.PUSH}, verbs
    for e, verb in enumerate(verbs):
        first_end = int(drawer_pair.c.seg.keyframe[e][1])  # the first edge's end
        if verb == drawer.PICK:  # the grasp and the lift (0.8 s after the fingers close)
            gap, opening = _gaps(drawer_pair, e, slice(0, first_end + 16))
            assert gap < GRASP_TOL and opening < DRAWER_TOL, (e, gap, opening)
        else:  # the box and the drawer at rest where the push left them
            gap, opening = _gaps(drawer_pair, e, slice(first_end, first_end + 16))
            assert gap < SLIDE_TOL and opening < SLIDE_TOL, (e, gap, opening)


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
