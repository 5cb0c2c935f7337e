"""A team of CPU threads sharing one kernel launch: fixed shares of the work and a spin barrier.

Taichi parallelises only a kernel's outermost loop and has no barrier. A kernel whose outermost
loop has one iteration per thread (``ti.loop_config(block_dim=1)``, Taichi's CPU pass
``make_cpu_multithreading_loop`` off, `kernels.init_taichi`) runs one task per thread for the
whole launch; its threads ("members") meet at `Team.barrier` between phases of work and each
takes the same contiguous share of a phase's items (`Team.share`). The barriers of a team of
one cost nothing.
"""

import taichi as ti

TEAM_SPIN_LIMIT = 1 << 26   # a barrier's spins before the team gives up: several seconds
TEAM_PAUSE = 16   # local operations between two looks of a spinning thread at the barrier
ARRIVED, GENERATION, FAILED = 1, 2, 3   # rows of Team.sync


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

    @ti.func
    def start(self):
        """Reset the arrival count and the failure flag (serial code before the team's loop)."""
        self.sync[ARRIVED, 0] = 0
        self.sync[FAILED, 0] = 0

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
