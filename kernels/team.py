"""A team of CPU threads sharing one kernel launch: fixed shares of the work and a spin barrier.

Taichi parallelises only a kernel's outermost loop and has no barrier. A kernel whose outermost
loop has one iteration per thread (``ti.loop_config(block_dim=1)``, Taichi's CPU pass
``make_cpu_multithreading_loop`` off, `kernels.init_taichi`) runs one task per thread for the
whole launch; its threads ("members") meet at `Team.barrier` between phases of work and each
takes the same contiguous share of a phase's items (`Team.share`). In the phases of every step,
a member that has done its share takes the rest of another's from its far end (`Team.claim`),
so that a thread slowed down (its share's load, or its core taken for a while by other work)
holds the others up at the barrier by a chunk at most. Which thread computes an item never
changes its result. The barriers of a team of one cost nothing.
"""

import taichi as ti

TEAM_SPIN_LIMIT = 1 << 26   # a barrier's spins before the team gives up: several seconds
TEAM_PAUSE = 16   # local operations between two looks of a spinning thread at the barrier
ARRIVED, GENERATION, FAILED = 1, 2, 3   # rows of Team.sync
CLAIMED_PHASES = 2   # phases whose chunks are claimed (`Team.claim`): indices 0 and 1


@ti.data_oriented
class Team:
    """The barrier and shares of a team of ``size`` threads.

    Parameters
    ----------
    size : int
        Threads in the team, >= 1; a launch with more than Taichi runs at once fails at its
        first barrier (`barrier`).
    """

    def __init__(self, size):
        self.size = int(size)
        # rows ARRIVED, GENERATION and FAILED, each counter in a 64-byte row of its own, away
        # from the fields every sphere reads (a spinning thread would otherwise evict them from
        # the other threads' caches)
        self.sync = ti.field(ti.i32, shape=(FAILED + 2, 16))
        self.spin_limit = ti.field(ti.i32, shape=())
        self.spin_limit[None] = TEAM_SPIN_LIMIT
        # claims[p, m, 0]: chunks of member m's share of phase p taken from its front (the low
        # 32 bits) and from its back (the high 32 bits), one 64-byte row each: a member's claims
        # on its own share stay in its core's cache until another member comes to help
        self.claims = ti.field(ti.i64, shape=(CLAIMED_PHASES, self.size, 8))

    @ti.func
    def start(self):
        """Reset the arrival count, the failure flag and the claims (serial code before the
        team's loop)."""
        self.sync[ARRIVED, 0] = 0
        self.sync[FAILED, 0] = 0
        for p in ti.static(range(CLAIMED_PHASES)):
            for m in range(self.size):
                self.claims[p, m, 0] = 0

    @ti.func
    def reset_claims(self, member, phase: ti.template()):
        """Member ``member``'s share of claimed phase ``phase`` untouched again, for the next
        time the phase runs: called between two barriers where no member claims in it."""
        self.claims[phase, member, 0] = 0

    @ti.func
    def claim(self, member, source, phase: ti.template(), count):
        """The next chunk of member ``source``'s share (`share`) of the ``count`` chunks of
        claimed phase ``phase``, for member ``member``: from the front of its own share, from
        the back of another's; -1 when that share has none left. One atomic add on the share's
        claim word decides (a chunk is taken once: the claims of a share are serialised, and
        each sees the chunks taken from both ends before it)."""
        k0, k1 = self.share(source, count)
        step = ti.cast(1, ti.i64)
        if member != source:
            step = step << 32
        old = self.claims[phase, source, 0]
        if ti.static(self.size > 1):
            old = ti.atomic_add(self.claims[phase, source, 0], step)
        else:   # no other member: no lock
            self.claims[phase, source, 0] = old + step
        back = old >> 32
        front = ti.cast(old - (back << 32), ti.i32)
        out = -1
        if front + ti.cast(back, ti.i32) < k1 - k0:
            out = k0 + front
            if member != source:
                out = k1 - 1 - ti.cast(back, ti.i32)
        return out

    @ti.func
    def failed(self):
        """1 if a member gave up waiting at a barrier (serial code after the team's loop)."""
        return self.sync[FAILED, 0]

    @ti.func
    def barrier(self):
        """Each member waits here until all have arrived: an arrival counter and a generation,
        only ever touched by atomics (which order the memory accesses around them). The last
        to arrive resets the counter and opens the next generation. A member that has spun
        ``spin_limit`` times in vain sets the failure flag: the team is not running at once.
        Returns the flag."""
        out = 0
        if ti.static(self.size > 1):
            sync = ti.static(self.sync)
            gen = ti.atomic_or(sync[GENERATION, 0], 0)
            if ti.atomic_add(sync[ARRIVED, 0], 1) == ti.static(self.size - 1):
                ti.atomic_sub(sync[ARRIVED, 0], ti.static(self.size))
                ti.atomic_add(sync[GENERATION, 0], 1)
            else:
                spins = 0
                limit = self.spin_limit[None]
                idle = 1.0
                while ti.atomic_or(sync[GENERATION, 0], 0) == gen and spins < limit:
                    spins += 1
                    for _ in range(TEAM_PAUSE):  # local work between two looks at the row
                        idle = 0.5 * idle + 1.0
                if spins >= limit or idle < 0.0:   # (idle is never < 0: it keeps the pause)
                    ti.atomic_or(sync[FAILED, 0], 1)
            out = ti.atomic_or(sync[FAILED, 0], 0)
        return out

    @ti.func
    def share(self, member, total):
        """Member ``member``'s share [c0, c1) of ``total`` items: the same contiguous run at
        every step, so each thread keeps working on the spheres (spatially sorted) whose data
        its core's caches hold."""
        size = ti.static(self.size)
        c0 = ti.cast(ti.cast(member, ti.i64) * total // size, ti.i32)
        c1 = ti.cast(ti.cast(member + 1, ti.i64) * total // size, ti.i32)
        return c0, c1
