"""The accounting's quiet test: can any particle have an event at this check?

Between two accounting checks (`pipeline.accounting.Detector.check`) most particles ride the
deck, and the check finds nothing. Reading every particle's state to the host to learn that
costs more than the steps between two checks on the quick study's bed, so the host first asks
this kernel how many particles lie where an event could be, in the deck's rest frame: outside
the domain box, beyond the discharge end, or under the top plate (below the plane of its bottom
face, within its outline seen from above: `pipeline.accounting.PlateBox.below`). Only when some
do, or when the engine has frozen a sphere since the last full check, does the host read the
states and run the full check.

Free spheres are tested at their centres and clumps at their centres of mass (the body state,
as the host reads it). A fibre's centre is the mass-weighted mean of its spheres' centres, so
its spheres are tested against the convex part of the conditions: the box, the discharge end
and the plate's plane without its outline (a bent fibre on the horizontal feed end, below the
inclined plate's plane, counts). Every face is widened by ``TOLERANCE`` so that rounding (the
host computes the same transformation in numpy) can only make the test say "maybe", never
"no" where the host would find an event.
"""

import numpy as np
import taichi as ti
from kernels import LOOPS

#: [m] margin by which every face of the test is widened (rounding, not physics)
TOLERANCE = 1e-9


@ti.data_oriented
class QuietTest:
    """The quiet test of one engine's spheres and clumps: the region's data in fields, set once
    (`set_region`), so that a test is one launch with few arguments (the launch's cost grows
    with its arguments, and a test must cost little beside the steps between two checks).

    Parameters
    ----------
    state : `kernels.state.State`; X : the clumps' centre field [m] (any vec3 field when
    there are no clumps); frozen : the engine's running count of frozen spheres
    (`kernels.engine.Engine.frozen`)
    """

    def __init__(self, state, X, frozen):
        self.s = state
        self.X = X
        self.frozen = frozen
        self.box = ti.Vector.field(3, ti.f64, shape=2)        # domain lo, hi (deck frame) [m]
        self.origin = ti.Vector.field(3, ti.f64, shape=())    # top plate: upper face centre [m]
        self.rot = ti.Matrix.field(3, 3, ti.f64, shape=())    # its axes as columns
        self.limits = ti.field(ti.f64, shape=4)               # half_len, half_wid, thick, end_y [m]

    def set_region(self, lo, hi, origin, rot, half_len, half_wid, thick, end_y):
        """The region (`pipeline.accounting.Detector.quiet_region`), deck frame [m]."""
        self.box.from_numpy(np.array([lo, hi], float))
        self.origin[None] = [float(v) for v in origin]
        self.rot.from_numpy(np.asarray(rot, float).reshape(1, 3, 3)[0])
        self.limits.from_numpy(np.array([half_len, half_wid, thick, end_y], float))

    @ti.func
    def _may_leave(self, x, fibre, centre, R, u):
        """1 when the lab-frame point x [m] may have an event (module docstring); ``fibre``:
        the plate's outline is not asked for."""
        p = centre + R.transpose() @ (x - centre - u)   # deck rest frame
        lo = self.box[0]
        hi = self.box[1]
        half_len = self.limits[0]
        half_wid = self.limits[1]
        thick = self.limits[2]
        out = 0
        for c in ti.static(range(3)):
            if p[c] < lo[c] + TOLERANCE or p[c] > hi[c] - TOLERANCE:
                out = 1
        if p.y > self.limits[3] - TOLERANCE:
            out = 1
        rot = self.rot[None]
        origin = self.origin[None]
        normal = ti.Vector([rot[0, 2], rot[1, 2], rot[2, 2]])
        d = (p - origin).dot(normal)   # above the plate's upper face [m]
        if d < -thick + TOLERANCE:
            if fibre:
                out = 1
            else:
                proj = p + ti.Vector([0.0, 0.0, -d / normal.z])   # straight up, as PlateBox.below
                loc = rot.transpose() @ (proj - origin)
                if ti.abs(loc.x) < half_wid + TOLERANCE and ti.abs(loc.y) < half_len + TOLERANCE:
                    out = 1
        return out

    @ti.kernel
    def count(self, n: ti.i32, nb: ti.i32, pose: ti.types.ndarray(dtype=ti.f64, ndim=1),
              frozen_seen: ti.i32) -> ti.i32:
        """How many live free spheres (of the first n: ``alive`` = 1, ``body`` < 0) and clump
        centres (the first nb rows of X) may have an accounting event at the deck pose
        ``pose`` (15,) (centre, the rotation R by rows, u [m]: x = centre + R (X - centre) + u),
        plus one when the engine's count of frozen spheres is no longer ``frozen_seen``; 0 =
        the accounting check would find no event."""
        s = self.s
        centre = ti.Vector([pose[0], pose[1], pose[2]])
        R = ti.Matrix([[pose[3], pose[4], pose[5]], [pose[6], pose[7], pose[8]],
                       [pose[9], pose[10], pose[11]]])
        u = ti.Vector([pose[12], pose[13], pose[14]])
        count = 0
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            if s.alive[i] == 1 and s.body[i] < 0:
                count += self._may_leave(s.pos[i], s.chain[i] >= 0, centre, R, u)
        ti.loop_config(serialize=LOOPS.serial)
        for b in range(nb):
            count += self._may_leave(self.X[b], False, centre, R, u)
        if self.frozen[None] != frozen_seen:
            count += 1
        return count
