"""pipeline/bench.py: the bidisperse bench bed is what it says (no Taichi)."""

import numpy as np
from scipy.spatial import cKDTree

from pipeline.bench import LARGE_RADIUS, SMALL_RADIUS, bidisperse_geometry


def test_bidisperse_bed_sizes_share_and_no_overlap():
    """7 % of the spheres are 20 mm, the rest 3 mm; none overlaps another, all lie inside the
    walled box and above the floor."""
    pos, radii, W, L = bidisperse_geometry(3000)
    assert len(pos) == len(radii) == 3000
    assert np.sum(radii == LARGE_RADIUS) == 210 and np.sum(radii == SMALL_RADIUS) == 2790
    pairs = np.array(sorted(cKDTree(pos).query_pairs(2 * LARGE_RADIUS)))
    gap = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1) - radii[pairs].sum(axis=1)
    assert gap.min() > 0.0
    assert np.all(np.abs(pos[:, 0]) + radii <= W / 2) and np.all(np.abs(pos[:, 1]) + radii <= L / 2)
    assert np.all(pos[:, 2] - radii > 0.0)
