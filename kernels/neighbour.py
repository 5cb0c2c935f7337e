"""Neighbour search: counting-sort cell grids and a Verlet list in CSR form holding the history.

Built every few steps (when some sphere has moved more than half the skin since the last build):

1. bin the live spheres into a uniform grid (cell size >= largest diameter + skin) by a
   counting sort: integer atomic counts, a prefix sum and a fill, so the order of spheres in a
   cell is the index order whatever the thread count; each slot also gets a copy of its
   sphere's position and radius (``binned``), which the scan of step 3 reads in a row. On the
   CPU the prefix sums and the fill are serial loops; on GPU backends (``parallel_scans``) they
   run in parallel: a chunked prefix sum (`exclusive_scan`), a fill by integer atomics, then
   each cell sorted back into index order -- the same integers, so the same lists, either way;
2. optionally re-sort the sphere arrays in cell order (spatial locality: 1.9x measured; the
   order runs through strips of columns, `CellGrid.flat`);
3. count the neighbours of each sphere within r_i + r_j + skin (both directions: a pair's side
   that goes through the pair buffer is gathered from its own entry, no float atomics; the
   counting pass without a branch per candidate), prefix-sum them into CSR offsets;
   each entry i -> j gets its mirror, the entry j -> i: the step evaluates a pair once, from
   its lower-indexed sphere, which also keeps the pair's tangential history, and writes each
   side's results into that side's entry (or, for a pair within one block of spheres, straight
   into both spheres' sums, `kernels.engine.Engine._pair_sweep`); the lower-indexed entries
   also form the half list that the step loops over;
   if the total exceeds the capacity an overflow flag is set and nothing is written: the host
   grows the storage and rebuilds (never a silent truncation);
4. fill the list, carrying the tangential history of pairs that were already listed.

Two levels for polydisperse beds (``small_radius > 0``, chosen by `two_level_split`): each
coarse cell lists its large spheres, then its small ones, and the small spheres are binned once
more in a fine grid of cells 2 r_s + skin. A large sphere scans the 27 coarse cells around it
(all spheres); a small one scans the large spheres of those cells and the 27 fine cells around
it. Every pair is still found from both sides, so the list is the same set of pairs as with one
grid, in another order; a 3 mm sphere among 20 mm roots then scans a few dozen candidates
instead of thousands.

Pairs that must not touch are left out here: members of one clump (body_i == body_j >= 0) and
bonded neighbours of one fibre (chain_i == chain_j >= 0, |link_i - link_j| <= 1).

Periodic width (``period > 0``): the box is periodic in x over [-W/2, W/2), W = ``period``.
Each grid has nx = floor(W / cell_size) >= 3 columns of width W / nx (>= cell_size), cell
columns wrap (x index modulo nx, any x is binned) and pair distances use the minimum image
(`min_image`). It is a compile-time switch of the kernels, as the two levels are: without
them the kernels are compiled exactly as before.
"""


import math

import numpy as np
import taichi as ti
from kernels import LOOPS


SCAN_CHUNK = 256   # entries one thread adds up in the parallel prefix sum
KEPT = 32          # neighbours per sphere that the counting pass keeps for the fill
KEPT_ROW = KEPT + 1  # a row of ``kept``: its last slot takes the candidates past KEPT
FILL, KEEP = 0, 1     # what a candidate scan does with the neighbours it finds


def parallel_scans_default() -> bool:
    """True on GPU backends, where a serial loop runs on one GPU thread; False on the CPU,
    whose few threads run the serial loops at little cost (the same result either way)."""
    return ti.lang.impl.current_cfg().arch not in (ti.x64, ti.arm64)


@ti.func
def exclusive_scan(src: ti.template(), dst: ti.template(), m, chunk_sum: ti.template(),
                   chunk_off: ti.template(), parallel: ti.template()):
    """dst[k] = src[0] + ... + src[k - 1] for k = 0..m (dst[0] = 0, dst[m] = the total).

    Integers, so every order of summation gives the same result. ``parallel``: chunks of
    SCAN_CHUNK entries are added up one chunk per thread, the chunk totals are scanned serially
    (chunk_sum, chunk_off: at least m / SCAN_CHUNK + 2 entries), then each chunk is written from
    its offset. Else one serial pass. Call it at a kernel's top level (its loops are the
    kernel's outermost loops).
    """
    if ti.static(parallel):
        n_chunks = (m + SCAN_CHUNK - 1) // SCAN_CHUNK
        for c in range(n_chunks):
            total = 0
            for k in range(c * SCAN_CHUNK, ti.min((c + 1) * SCAN_CHUNK, m)):
                total += src[k]
            chunk_sum[c] = total
        _serial_scan(chunk_sum, chunk_off, n_chunks)
        for c in range(n_chunks):
            run = chunk_off[c]
            for k in range(c * SCAN_CHUNK, ti.min((c + 1) * SCAN_CHUNK, m)):
                dst[k] = run
                run += src[k]
        dst[m] = chunk_off[n_chunks]
    else:
        _serial_scan(src, dst, m)


@ti.func
def _serial_scan(src: ti.template(), dst: ti.template(), m):
    """`exclusive_scan` in one serial pass."""
    ti.loop_config(serialize=True)
    for k in range(m + 1):
        if k == 0:
            dst[0] = 0
        else:
            dst[k] = dst[k - 1] + src[k - 1]


def _scan_fields(m):
    """The chunk_sum and chunk_off fields of `exclusive_scan` for up to m entries."""
    size = m // SCAN_CHUNK + 2
    return ti.field(ti.i32, shape=size), ti.field(ti.i32, shape=size)


def _pow2(k):
    """Smallest power of two >= k (at least 64)."""
    return 1 << max(6, (int(k) - 1).bit_length())


@ti.func
def min_image(d, W, inv_W):
    """Vector d with its x component replaced by the nearest image across the period W [m]
    (inv_W = 1/W)."""
    out = d
    out[0] = d[0] - W * ti.round(d[0] * inv_W)
    return out


@ti.func
def _position_in_row(entries: ti.template(), begin, end, j):
    """Position of the entry j among entries[begin:end] (-1: none; a row holds j at most once).
    Without a branch per entry: where the match lies in the row varies from row to row, and a
    branch on it mispredicts about once per search."""
    found = -1
    for q in range(begin, end):
        found = ti.select(entries[q] == j, q, found)
    return found


@ti.func
def excluded(bi, bj, ci, cj, li, lj):
    """True for pairs that never touch: same clump, or neighbouring links of one fibre."""
    return (bi >= 0 and bi == bj) or (ci >= 0 and ci == cj and ti.abs(li - lj) <= 1)


# bucket layouts of a CellGrid (compile-time switch of its binning kernel)
ALL_SPHERES = 0    # one bucket per cell: every live sphere
LARGE_SMALL = 1    # two buckets per cell: the large spheres of the cell, then the small ones
SMALL_ONLY = 2     # one bucket per cell: the small spheres only
TILE = 4           # columns per strip of the cell order (`CellGrid.flat`)


@ti.data_oriented
class CellGrid:
    """A uniform cell grid over a box, filled by a deterministic counting sort.

    Parameters
    ----------
    state : kernels.state.State
    lo, hi : (3,) float
        Box [m]; spheres outside it are binned into the border cells (correct, slower).
    cell_size : float
        Cell edge [m].
    period : float
        Periodic width W [m] in x (0 = none): the box then spans x in [-W/2, W/2) in
        nx = floor(W / cell_size) columns, nx >= 3 (else ValueError).
    layout : ALL_SPHERES, LARGE_SMALL or SMALL_ONLY
        What each cell holds (bucket ``b`` of a sphere: its cell, or 2 x cell + small).
    parallel_scans : bool
        Prefix sum and fill in parallel (GPU backends) or serially (CPU); the same result.

    Raises ValueError when the box needs more than 50 million cells.
    """

    def __init__(self, state, lo, hi, cell_size, period, layout=ALL_SPHERES, parallel_scans=False):
        self.state = state
        self.layout = layout
        self.parallel = bool(parallel_scans)
        lo = np.array(lo, float)
        hi = np.array(hi, float)
        inv_h = np.full(3, 1.0 / cell_size)
        if period > 0.0:
            lo[0], hi[0] = -0.5 * period, 0.5 * period
        dims = np.maximum(1, np.ceil((hi - lo) / cell_size).astype(int))
        if period > 0.0:
            nx = int(math.floor(period / cell_size * (1.0 + 1e-12)))
            if nx < 3:
                raise ValueError(f"periodic width {period:.4g} m holds fewer than 3 "
                                 f"neighbour cells of {cell_size:.4g} m (2 x largest radius + "
                                 f"skin): make it at least {3 * cell_size:.4g} m")
            dims[0] = nx
            inv_h[0] = nx / period
        self.dims_host = tuple(int(d) for d in dims)
        # storage sizes are rounded up to powers of two and the grid shape is a runtime value,
        # so that runs of similar size share compiled kernels (a new shape recompiles)
        n_cells = max(_pow2(int(np.prod(dims))), 1 << 16)
        if n_cells > 50_000_000:
            raise ValueError(f"domain: {n_cells} grid cells, the domain is too large for "
                             f"cells of {cell_size:.3g} m")
        per_cell = 2 if layout == LARGE_SMALL else 1
        self.n_buckets = n_cells * per_cell                  # storage
        self.n_used = int(np.prod(dims)) * per_cell          # buckets of this box; the next: spheres not held
        self.lo = ti.Vector.field(3, ti.f64, shape=())
        self.inv_h = ti.Vector.field(3, ti.f64, shape=())
        self.dims = ti.Vector.field(3, ti.i32, shape=())
        self.lo[None] = lo.tolist()
        self.inv_h[None] = inv_h.tolist()
        self.dims[None] = list(self.dims_host)
        # one extra bucket at the end for spheres that are not alive (or not held)
        self.count = ti.field(ti.i32, shape=self.n_buckets + 1)
        self.start = ti.field(ti.i32, shape=self.n_buckets + 2)
        self.spheres = ti.field(ti.i32, shape=state.capacity)   # sphere indices, bucket order
        # (x, y, z [m], radius [m]) of spheres[m]: the list build reads a run of cells as one run
        # of 32-byte rows, not a 128-byte record per candidate scattered over the state
        self.binned = ti.Vector.field(4, ti.f64, shape=state.capacity)
        self.bucket = ti.field(ti.i32, shape=state.capacity)
        self.chunk_sum, self.chunk_off = _scan_fields(max(self.n_buckets + 1, state.capacity))
        if self.parallel:
            self.unheld = ti.field(ti.i32, shape=state.capacity)
            self.unheld_rank = ti.field(ti.i32, shape=state.capacity + 1)

    @ti.func
    def cell_of(self, x, periodic: ti.template()):
        c = ti.cast(ti.floor((x - self.lo[None]) * self.inv_h[None]), ti.i32)
        if ti.static(periodic):
            c[0] = c[0] % self.dims[None][0]   # Python-style modulo: any x has a column
        c = ti.min(ti.max(c, 0), self.dims[None] - 1)
        return c

    @ti.func
    def flat(self, c):
        """Index of cell c (vec3 of i32) in [0, nx ny nz): z varies fastest, then x within a
        strip of `TILE` columns, then y, then the strip. Consecutive spheres in this order
        (after a re-sort) fill a compact patch of columns, so most of the pairs of a block of
        the pair sweep (`kernels.engine.Engine._pair_sweep`) lie within the block: 83 % of
        the touching pairs against 66 % with x, y, z in turn on the standard bench bed."""
        dims = self.dims[None]
        x0 = c[0] // TILE * TILE   # the strip's first column; the last strip may be narrower
        cols = ti.min(TILE, dims[0] - x0)
        return ((x0 * dims[1] + c[1] * cols) + c[0] - x0) * dims[2] + c[2]

    @ti.func
    def neighbour_row(self, c3, d, periodic: ti.template()):
        """Flat indices (first, last) of the cells of the d-th (0..8) z-row of the 3x3x3 block
        around c3, inside the box; last < first when the row is outside. The cells of a z-row
        are consecutive (z varies fastest in `flat`), so their buckets are one run of
        ``spheres``, in the order of the 27-cell block."""
        cx = c3[0] + d // 3 - 1
        cy = c3[1] + d % 3 - 1
        dims = self.dims[None]
        if ti.static(periodic):
            cx = cx % dims[0]   # nx >= 3: the three columns are distinct
        first = 0
        last = -1
        if cx >= 0 and cx < dims[0] and cy >= 0 and cy < dims[1]:
            first = self.flat(ti.Vector([cx, cy, ti.max(c3[2] - 1, 0)]))
            last = self.flat(ti.Vector([cx, cy, ti.min(c3[2] + 1, dims[2] - 1)]))
        return first, last

    def bin(self, n, small_radius, periodic):
        """Counting sort of the live spheres into buckets (`_bin`)."""
        self._bin(n, self.n_used, small_radius, periodic)

    @ti.func
    def run_range(self, first, last, large_only):
        """[begin, end) positions in ``spheres`` of the spheres of cells first..last (flat
        indices, consecutive); with LARGE_SMALL buckets and ``large_only``, the large ones of
        cell ``first`` only (the caller takes the row's cells one by one)."""
        begin = self.start[first]
        end = self.start[last + 1]
        if ti.static(self.layout == LARGE_SMALL):   # buckets 2c (large) and 2c + 1 (small)
            begin = self.start[2 * first]
            end = self.start[2 * last + 2]
            if large_only:
                end = self.start[2 * first + 1]
        return begin, end

    @ti.kernel
    def _bin(self, n: ti.i32, n_used: ti.i32, small_radius: ti.f64, periodic: ti.template()):
        """Integer atomic counts, a prefix sum and a fill over the n_used buckets of the box
        (not the whole storage), so a bucket lists its spheres in index order."""
        ti.loop_config(serialize=LOOPS.serial)
        for b in range(n_used + 1):
            self.count[b] = 0
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self.bin_one(i, n_used, small_radius, periodic)
        exclusive_scan(self.count, self.start, n_used + 1, self.chunk_sum, self.chunk_off,
                       self.parallel)
        if ti.static(self.parallel):
            # the spheres not held (often many, after a long run) get their rank by a prefix sum
            for i in range(n):
                self.unheld[i] = ti.cast(self.bucket[i] == n_used, ti.i32)
            exclusive_scan(self.unheld, self.unheld_rank, n, self.chunk_sum, self.chunk_off, True)
            for i in range(n):   # the others take slots in any order ...
                b = self.bucket[i]
                if b == n_used:
                    self.spheres[self.start[b] + self.unheld_rank[i]] = i
                else:
                    self.spheres[self.start[b + 1] - ti.atomic_sub(self.count[b], 1)] = i
            for b in range(n_used):   # ... then each cell's bucket is put back in index order
                for k in range(self.start[b] + 1, self.start[b + 1]):
                    v = self.spheres[k]
                    q = k
                    # both operands are evaluated (no short circuit): keep the index in range
                    while q > self.start[b] and self.spheres[ti.max(q - 1, 0)] > v:
                        self.spheres[q] = self.spheres[q - 1]
                        q -= 1
                    self.spheres[q] = v
        else:
            ti.loop_config(serialize=True)
            for i in range(n):
                self.place_one(i)
        ti.loop_config(serialize=LOOPS.serial)
        for m in range(n):
            self.copy_binned(m)

    @ti.func
    def bin_one(self, i, n_used, small_radius, periodic: ti.template()):
        """Sphere i's bucket (n_used: not alive), counted by an integer atomic."""
        s = self.state
        b = n_used
        if s.alive[i]:
            c = self.flat(self.cell_of(s.pos[i], periodic))
            small = s.radius[i] <= small_radius
            if ti.static(self.layout == ALL_SPHERES):
                b = c
            if ti.static(self.layout == LARGE_SMALL):
                b = 2 * c + ti.cast(small, ti.i32)
            if ti.static(self.layout == SMALL_ONLY):
                if small:
                    b = c
        self.bucket[i] = b
        ti.atomic_add(self.count[b], 1)

    @ti.func
    def copy_binned(self, m):
        """Position and radius of the sphere in bucket slot m into ``binned`` (after the fill)."""
        j = self.spheres[m]
        x = self.state.pos[j]
        self.binned[m] = ti.Vector([x[0], x[1], x[2], self.state.radius[j]])

    @ti.func
    def place_one(self, i):
        """Sphere i into the last free slot of its bucket: called for i = 0, 1, ... in turn
        (serially) after the prefix sum, it lists each bucket's spheres in index order."""
        b = self.bucket[i]
        self.spheres[self.start[b + 1] - self.count[b]] = i
        self.count[b] = self.count[b] - 1


def two_level_split(radii, skin, max_radius):
    """Radius [m] up to which spheres are 'small' and get their own fine grid, or 0.

    The list build scans, for each sphere, the 27 cells around it. With one grid of cells
    2 R_max + skin, a small sphere among large ones scans far more candidates than can touch
    it. With two levels (LAMMPS' ``neigh_modify multi`` idea, two classes): small spheres find
    each other in a grid of cells 2 r_s + skin and the large ones in the large bucket of the
    coarse grid; large spheres scan the coarse grid. For radii drawn as given (with their
    multiplicity) and spheres spread evenly, the candidates scanned are proportional to

        two levels: N_s^2 h_f^3 + N_s N_L h_c^3 + N_L N h_c^3,   one level: N^2 h_c^3

    (h_f = 2 r_s + skin, h_c = 2 R_max + skin). Returns the r_s that minimises the first,
    when it is at most half the second, and 0 (one level) otherwise.
    """
    r = np.sort(np.asarray(radii, float).ravel())
    if len(r) == 0:
        return 0.0
    h_c = 2.0 * max_radius + skin
    n = len(r)
    best, best_cost = 0.0, 0.5 * n * n * h_c ** 3
    for r_s in np.unique(r):
        h_f = 2.0 * r_s + skin
        if h_f > 0.5 * h_c:
            break
        n_s = np.searchsorted(r, r_s, side="right")
        n_l = n - n_s
        cost = n_s * n_s * h_f ** 3 + n_s * n_l * h_c ** 3 + n_l * n * h_c ** 3
        if cost < best_cost:
            best, best_cost = float(r_s), cost
    return best


@ti.data_oriented
class Neighbours:
    """Cell grid(s) + CSR Verlet list for a `kernels.state.State`.

    Parameters
    ----------
    state : kernels.state.State
    lo, hi : (3,) float
        Grid box [m]; spheres outside it are binned into the border cells (correct, slower).
    cell_size : float
        Grid spacing [m], at least the largest diameter plus the skin.
    skin : float
        Verlet skin [m].
    pair_capacity : int
        Initial number of list entries (grows on overflow).
    period : float
        Periodic width W [m] in x, the box then spans x in [-W/2, W/2) whatever lo, hi say
        (0 = not periodic). Raises ValueError when W holds fewer than 3 cells.
    small_radius : float
        Spheres of radius <= this [m] are 'small' and also binned in a fine grid of cells
        2 small_radius + skin (`two_level_split`); 0 = one grid. Ignored (one grid) when the
        fine cells would not be at most half the coarse ones, or would be too many.
    parallel_scans : bool or None
        Prefix sums and cell fills in parallel (`CellGrid`); None: on GPU backends only.
    """

    def __init__(self, state, lo, hi, cell_size, skin, pair_capacity, period=0.0, small_radius=0.0,
                 parallel_scans=None):
        self.state = state
        if parallel_scans is None:
            parallel_scans = parallel_scans_default()
        self.skin = float(skin)
        self.period = float(period)
        self.periodic = self.period > 0.0
        fine_size = 2.0 * small_radius + self.skin
        self.fine = None
        if small_radius > 0.0 and fine_size <= 0.5 * cell_size:
            try:
                self.fine = CellGrid(state, lo, hi, fine_size, self.period, SMALL_ONLY, parallel_scans)
            except ValueError:   # too many fine cells: one grid
                self.fine = None
        self.two_level = self.fine is not None
        self.small_radius = float(small_radius) if self.two_level else 0.0
        self.grid = CellGrid(state, lo, hi, cell_size, self.period,
                             LARGE_SMALL if self.two_level else ALL_SPHERES, parallel_scans)
        self.grid_dims = self.grid.dims_host
        cap = state.capacity
        self.period_f = ti.field(ti.f64, shape=())     # W [m] (0: not periodic)
        self.inv_period_f = ti.field(ti.f64, shape=())
        self.period_f[None] = self.period
        self.inv_period_f[None] = 1.0 / self.period if self.periodic else 0.0
        self.skin_f = ti.field(ti.f64, shape=())
        self.skin_f[None] = self.skin
        self.small_radius_f = ti.field(ti.f64, shape=())
        self.small_radius_f[None] = self.small_radius
        self.perm = ti.field(ti.i32, shape=cap)
        self.nbr_count = ti.field(ti.i32, shape=cap)
        self.kept = ti.field(ti.i32, shape=cap * KEPT_ROW)   # the counting pass's finds (`_fill`)
        self.half_count = ti.field(ti.i32, shape=cap)   # per sphere: entries with j > i
        self.half_off = ti.field(ti.i32, shape=cap + 1)
        self.off = ti.field(ti.i32, shape=cap + 1)
        self.old_off = ti.field(ti.i32, shape=cap + 1)
        self.x_ref = ti.Vector.field(3, ti.f64, shape=cap)
        self.max_disp2 = ti.field(ti.f64, shape=())
        self.n_half = ti.field(ti.i32, shape=())     # pairs in the half list
        self.overflow = ti.field(ti.i32, shape=())
        self.total = ti.field(ti.i32, shape=())
        self.n_pairs = 0  # host copy of the live list length
        self.builds = 0
        self.grows = 0
        self._alloc_pairs(_pow2(int(pair_capacity)))

    def _alloc_pairs(self, pair_capacity):
        """(Re)allocate the list storage; kernels get the fields as template arguments, so new
        fields simply compile new kernel instances."""
        self.pair_capacity = pair_capacity
        self.nbr = ti.field(ti.i32, shape=pair_capacity)
        self.hist = ti.Vector.field(3, ti.f64, shape=pair_capacity)
        # per entry i -> j: its mirror (the entry j -> i) and the pair's results of this step on
        # sphere i: force f, torque t of the tangential force, rolling torque q, valid where
        # ``touch`` is set (kernels.engine); both sides are written by the lower-indexed one
        vec3 = ti.types.vector(3, ti.f64)
        self.buf = ti.Struct.field({"f": vec3, "t": vec3, "q": vec3, "touch": ti.i32,
                                    "mirror": ti.i32}, shape=pair_capacity, layout=ti.Layout.SOA)
        # the half list: positions c < n_half hold one entry k (i -> j, j > i) of each pair, its
        # spheres i and j, so the step visits each pair once in one flat loop, without testing
        # j > i entry by entry (a branch that mispredicts about half the time), and reads j
        # without the entry (a dependent load fewer before j's position); ``near`` is the pair
        # sweep's scratch: the positions in reach, listed in each block's own stretch
        self.half = ti.Struct.field({"k": ti.i32, "i": ti.i32, "j": ti.i32, "near": ti.i32},
                                    shape=pair_capacity, layout=ti.Layout.SOA)
        self.old_nbr = ti.field(ti.i32, shape=pair_capacity)
        self.old_hist = ti.Vector.field(3, ti.f64, shape=pair_capacity)
        self.n_pairs = 0

    def grow(self, needed):
        """Grow the list storage to 1.5x `needed` entries during a build.

        The saved previous list (``old_nbr``, ``old_hist``, the source of the history transfer)
        is carried into the new storage, so no tangential history is lost.
        """
        old = (self.old_nbr.to_numpy(), self.old_hist.to_numpy())
        self._alloc_pairs(_pow2(int(1.5 * needed) + 1024))
        nb = np.zeros(self.pair_capacity, np.int32)
        hs = np.zeros((self.pair_capacity, 3))
        nb[: len(old[0])] = old[0]
        hs[: len(old[1])] = old[1]
        self.old_nbr.from_numpy(nb)
        self.old_hist.from_numpy(hs)
        self.grows += 1

    # ----------------------------------------------------------------- kernels
    @ti.kernel
    def _cell_order_perm(self, n: ti.i32):
        # new sphere k is old sphere perm[k]: the k-th in cell order (the caller permutes, re-bins)
        ti.loop_config(serialize=LOOPS.serial)
        for k in range(n):
            self.perm[k] = self.grid.spheres[k]

    @ti.kernel
    def _save_old(self, n: ti.i32, n_pairs: ti.i32, nbr: ti.template(), hist: ti.template(),
                  old_nbr: ti.template(), old_hist: ti.template()):
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n + 1):
            self.old_off[i] = self.off[i]
        ti.loop_config(serialize=LOOPS.serial)
        for k in range(n_pairs):
            self.save_old_entry(k, nbr, hist, old_nbr, old_hist)

    @ti.func
    def save_old_entry(self, k, nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                       old_hist: ti.template()):
        """Entry k of the list into the previous list (the source of the history transfer)."""
        old_nbr[k] = nbr[k]
        old_hist[k] = hist[k]

    @ti.func
    def _consider(self, i, xi, ri, skin, grouped, j, xr, cnt, write: ti.template(),
                  nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                  old_hist: ti.template(), periodic: ti.template()):
        """List candidate j of sphere i (at xi, radius ri [m]) if it lies within r_i + r_j + skin
        and may touch (xr: j's position and radius, from the grid's ``binned``; ``grouped``: i
        belongs to a clump or a fibre, so some candidates may be excluded); returns the count of
        i's listed neighbours so far. ``write``: FILL writes entry off[i] + cnt
        (`_list_entry`); KEEP (counting pass) keeps j in i's row of ``kept`` (its first KEPT
        neighbours: the fill copies them instead of scanning again)."""
        s = self.state
        cut = ri + xr[3] + skin
        r = xi - ti.Vector([xr[0], xr[1], xr[2]])
        if ti.static(periodic):
            r = min_image(r, self.period_f[None], self.inv_period_f[None])
        keep = r.dot(r) < cut * cut and j != i   # both evaluated: no branch
        if grouped and keep:
            # the exclusion reads the cold clump and fibre ids: only for candidates in reach of
            # a sphere of a clump or fibre (for the others it cannot apply)
            keep = not excluded(s.body[i], s.body[j], s.chain[i], s.chain[j], s.link[i],
                                s.link[j])
        if ti.static(write == KEEP):
            # j goes into the next slot whether kept or not, and counts only if kept: a branch
            # on it would mispredict for most candidates in reach
            self.kept[i * KEPT_ROW + ti.min(cnt, KEPT)] = j
            cnt += ti.cast(keep, ti.i32)
        if ti.static(write == FILL):
            if keep:
                self._list_entry(i, j, cnt, nbr, hist, old_nbr, old_hist)
                cnt += 1
        return cnt

    @ti.func
    def _list_entry(self, i, j, cnt, nbr: ti.template(), hist: ti.template(),
                    old_nbr: ti.template(), old_hist: ti.template()):
        """Write entry off[i] + cnt (i -> j) and its history (past the storage: nothing)."""
        k = self.off[i] + cnt
        if k < ti.static(nbr.shape[0]):
            nbr[k] = j
            # the history is kept in the lower-indexed sphere's entry (kernels.engine), now
            # and at the last build: only that entry looks it up, the other stays 0
            h = ti.Vector([0.0, 0.0, 0.0])
            if j > i:
                oa = ti.min(self.perm[i], self.perm[j])
                ob = ti.max(self.perm[i], self.perm[j])
                old = _position_in_row(old_nbr, self.old_off[oa], self.old_off[oa + 1], ob)
                if old >= 0:
                    h = old_hist[old]
            hist[k] = h

    @ti.func
    def _scan_grid(self, grid: ti.template(), i, large_only, cnt, write: ti.template(),
                   nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                   old_hist: ti.template(), periodic: ti.template()):
        """`_consider` every sphere of the 27 cells of ``grid`` around sphere i (their large ones
        only with ``large_only``), in the cells' flat-index order; returns the count so far."""
        xi = self.state.pos[i]
        ri = self.state.radius[i]
        skin = self.skin_f[None]   # hoisted: loaded once per sphere, not per candidate
        grouped = self.state.body[i] >= 0 or self.state.chain[i] >= 0
        c3 = grid.cell_of(xi, periodic)
        # a dynamic loop over the 9 z-rows (a static unroll multiplies compile time), each one
        # run of buckets: 9 iterations of the loop, not 27
        for d in range(9):
            first, last = grid.neighbour_row(c3, d, periodic)
            pieces = 1   # the whole row at once, unless only its large buckets are wanted
            if large_only:
                pieces = last - first + 1
            for p in range(pieces):
                begin, end = grid.run_range(first + p, last, large_only)
                for m in range(begin, end):
                    cnt = self._consider(i, xi, ri, skin, grouped, grid.spheres[m],
                                         grid.binned[m], cnt, write, nbr, hist, old_nbr,
                                         old_hist, periodic)
        return cnt

    @ti.func
    def _scan_neighbours(self, i, write: ti.template(), nbr: ti.template(), hist: ti.template(),
                         old_nbr: ti.template(), old_hist: ti.template(), periodic: ti.template(),
                         two_level: ti.template()):
        """Candidates of sphere i: the 27 coarse cells around it (their large spheres only if i
        is small and the fine grid holds the small ones), then, for a small i, the 27 fine cells."""
        small = 0
        if ti.static(two_level):
            small = ti.cast(self.state.radius[i] <= self.small_radius_f[None], ti.i32)
        cnt = self._scan_grid(self.grid, i, small, 0, write, nbr, hist, old_nbr, old_hist, periodic)
        if ti.static(two_level):
            if small:
                cnt = self._scan_grid(self.fine, i, 0, cnt, write, nbr, hist, old_nbr, old_hist,
                                      periodic)
        return cnt

    @ti.kernel
    def _count(self, n: ti.i32, pair_capacity: ti.i32, nbr: ti.template(), hist: ti.template(),
               old_nbr: ti.template(), old_hist: ti.template(), periodic: ti.template(),
               two_level: ti.template(), identity: ti.template()) -> ti.i32:
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self.count_one(i, nbr, hist, old_nbr, old_hist, periodic, two_level, identity)
        return self.count_total(n, pair_capacity)

    @ti.func
    def count_one(self, i, nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                  old_hist: ti.template(), periodic: ti.template(), two_level: ti.template(),
                  identity: ti.template()):
        """Counting pass of sphere i: its neighbours counted and its first KEPT kept; with
        ``identity`` (not re-sorted: sphere i was sphere i at the last build) also perm[i]."""
        if ti.static(identity):
            self.perm[i] = i
        c = 0
        if self.state.alive[i]:
            c = self._scan_neighbours(i, KEEP, nbr, hist, old_nbr, old_hist, periodic, two_level)
        self.nbr_count[i] = c

    @ti.func
    def count_total(self, n, pair_capacity):
        """After the counting pass (serial part): the row offsets, the total and the overflow
        flag (total > pair_capacity). Returns the total."""
        exclusive_scan(self.nbr_count, self.off, n, self.grid.chunk_sum, self.grid.chunk_off,
                       self.grid.parallel)
        self.total[None] = self.off[n]
        self.overflow[None] = ti.cast(self.off[n] > pair_capacity, ti.i32)
        return self.off[n]

    @ti.kernel
    def _count_fill(self, n: ti.i32, nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                    old_hist: ti.template(), buf: ti.template(), half: ti.template(),
                    periodic: ti.template(), two_level: ti.template(),
                    identity: ti.template()) -> ti.i32:
        """`_count` and `_fill` in one scan, on one thread: sphere i's entries start where
        i - 1's ended, so each candidate is examined once, not twice. The same list, in the same
        order. Returns the entries needed; if they exceed the storage, the list is incomplete
        (the caller grows the storage and builds again)."""
        if ti.static(identity):
            ti.loop_config(serialize=True)
            for i in range(n):
                self.perm[i] = i
        self.off[0] = 0
        ti.loop_config(serialize=True)
        for i in range(n):
            c = 0
            if self.state.alive[i]:
                c = self._scan_neighbours(i, FILL, nbr, hist, old_nbr, old_hist, periodic, two_level)
            self.nbr_count[i] = c
            self.off[i + 1] = self.off[i] + c
            self.x_ref[i] = self.state.pos[i]
        total = self.off[n]
        self.total[None] = total
        self.overflow[None] = ti.cast(total > ti.static(nbr.shape[0]), ti.i32)
        if total <= ti.static(nbr.shape[0]):
            self.max_disp2[None] = 0.0
            self._mirror_loop(n, nbr, hist, buf, half)
        return total

    @ti.kernel
    def _fill(self, n: ti.i32, nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
              old_hist: ti.template(), buf: ti.template(), half: ti.template(),
              periodic: ti.template(), two_level: ti.template()):
        """Write the list counted by `_count`, then index its mirrors (one launch: the second
        loop starts when the first has finished)."""
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self.fill_one(i, nbr, hist, old_nbr, old_hist, periodic, two_level)
        self.max_disp2[None] = 0.0
        self._mirror_loop(n, nbr, hist, buf, half)

    @ti.func
    def fill_one(self, i, nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                 old_hist: ti.template(), periodic: ti.template(), two_level: ti.template()):
        """Sphere i's row of the list counted by `count_one` and its reference position. Its
        neighbours come from ``kept``, in the order of the scan, unless it has more than KEPT:
        then it scans again."""
        if self.state.alive[i]:
            c = self.nbr_count[i]
            if c <= KEPT:
                for q in range(c):
                    self._list_entry(i, self.kept[i * KEPT_ROW + q], q, nbr, hist, old_nbr,
                                     old_hist)
            else:
                self._scan_neighbours(i, FILL, nbr, hist, old_nbr, old_hist, periodic,
                                      two_level)
        self.x_ref[i] = self.state.pos[i]

    @ti.kernel
    def _mirror(self, n: ti.i32, nbr: ti.template(), hist: ti.template(), buf: ti.template(),
                half: ti.template()):
        self._mirror_loop(n, nbr, hist, buf, half)

    @ti.func
    def _mirror_loop(self, n, nbr: ti.template(), hist: ti.template(), buf: ti.template(),
                     half: ti.template()):
        """buf[k].mirror: for entry k (i -> j), the entry j -> i (`mirror_one`). Then the half
        list (``half``, ``n_half``): the entries with j > i in list order, placed by a count and
        a prefix sum (no atomics, so the same list for any thread count; `half_one`)."""
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self.mirror_one(i, nbr, buf)
        self.half_total(n)
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self.half_one(i, nbr, hist, buf, half)

    @ti.func
    def mirror_one(self, i, nbr: ti.template(), buf: ti.template()):
        """The mirrors of sphere i's entries toward lower-indexed spheres (the list holds every
        pair from both sides; the higher-indexed sphere finds it and writes both), and the count
        of its entries with j > i."""
        count = 0
        for k in range(self.off[i], self.off[i + 1]):
            j = nbr[k]
            if j < i:
                q = _position_in_row(nbr, self.off[j], self.off[j + 1], i)
                if q >= 0:   # always, in a list that holds each pair from both sides
                    buf[k].mirror = q
                    buf[q].mirror = k   # j's entry: written by this sphere only
            else:
                count += 1
        self.half_count[i] = count

    @ti.func
    def half_total(self, n):
        """Serial part of the half list: each sphere's first position in it, and its length."""
        exclusive_scan(self.half_count, self.half_off, n, self.grid.chunk_sum, self.grid.chunk_off,
                       self.grid.parallel)
        self.n_half[None] = self.half_off[n]

    @ti.func
    def half_one(self, i, nbr: ti.template(), hist: ti.template(), buf: ti.template(),
                 half: ti.template()):
        """Sphere i's entries with j > i into the half list, each flagged in ``buf.touch`` when
        it carries a history (the step then resets it if the pair is apart); the other entries
        are not flagged."""
        c = self.half_off[i]
        for k in range(self.off[i], self.off[i + 1]):
            buf[k].touch = ti.cast(nbr[k] > i and (hist[k] != 0.0).any(), ti.i32)
            if nbr[k] > i:
                half[c].k = k
                half[c].i = i
                half[c].j = nbr[k]
                c += 1

    # ------------------------------------------------------------------- host
    def fields(self):
        """(nbr, hist, old_nbr, old_hist): the current list fields, passed to kernels."""
        return self.nbr, self.hist, self.old_nbr, self.old_hist

    def save_old(self):
        """Keep the current list and history for the transfer into the next list."""
        n = self.state.n
        self._save_old(n, self.n_pairs, *self.fields())

    def grids(self):
        """The cell grids: the coarse one, then the fine one if there are two levels."""
        return (self.grid, self.fine) if self.two_level else (self.grid,)

    def bin(self):
        for grid in self.grids():
            grid.bin(self.state.n, self.small_radius, self.periodic)

    def build_lists(self, resorted=False):
        """Count, check capacity, fill. Returns False (and sets `overflow`) when the storage was
        too small; the caller grows it (`grow`) and calls again."""
        n = self.state.n
        if LOOPS.serial:   # one scan (`_count_fill`)
            total = self._count_fill(n, *self.fields(), self.buf, self.half, self.periodic,
                                     self.two_level, not resorted)
        else:
            total = self._count(n, self.pair_capacity, *self.fields(), self.periodic, self.two_level,
                                not resorted)
            if total <= self.pair_capacity:
                self._fill(n, *self.fields(), self.buf, self.half, self.periodic,
                           self.two_level)   # and the mirrors
        if total > self.pair_capacity:
            return False, total
        self.n_pairs = total
        self.builds += 1
        return True, total

    def index_mirrors(self):
        """Find every entry's mirror (after a build, or after the list was put back from a
        checkpoint)."""
        self._mirror(self.state.n, self.nbr, self.hist, self.buf, self.half)

    def needs_rebuild(self):
        """True when some sphere moved more than half the skin since the last build."""
        return 2.0 * math.sqrt(max(self.max_disp2[None], 0.0)) >= self.skin
