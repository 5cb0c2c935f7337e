"""kernels.team: the claims of a phase's chunks by a team of two threads."""

import numpy as np


def test_a_member_done_with_its_share_takes_the_rest_of_another_from_its_back():
    """Two members, 12 chunks (6 each). Member 0 starts claiming only once member 1, done
    with its own share, has taken one of member 0's chunks: member 1 then holds all of its own
    share and a run at the back of member 0's, member 0 the run in front of it, and every
    chunk is taken exactly once."""
    import taichi as ti
    from kernels import init_taichi
    from kernels.team import Team

    init_taichi(threads=2)
    try:
        team = Team(2)
        count = 12
        owner = ti.field(ti.i32, shape=count)   # the member that claimed each chunk
        times = ti.field(ti.i32, shape=count)   # how many times each was claimed
        waited = ti.field(ti.i32, shape=())

        @ti.kernel
        def run() -> ti.i32:
            team.start()
            ti.loop_config(block_dim=1)
            for member in range(2):
                if member == 0:   # wait until member 1 has taken from the back of this share
                    spins = 0
                    one_back = ti.cast(1, ti.i64) << 32
                    while ti.atomic_or(team.claims[0, 0, 0], 0) < one_back and spins < 1 << 28:
                        spins += 1
                    waited[None] = spins
                src = 0
                while src < 2:
                    c = team.claim(member, (member + src) % 2, 0, count)
                    if c < 0:
                        src += 1
                    else:
                        owner[c] = member
                        ti.atomic_add(times[c], 1)
            return team.failed()

        assert run() == 0
        assert waited[None] < 1 << 28   # member 1 did take from member 0's share
        got, claimed = owner.to_numpy(), times.to_numpy()
    finally:
        ti.reset()
    assert np.array_equal(claimed, np.ones(count))
    assert np.all(got[6:] == 1)   # member 1's own share
    front = got[:6]
    taken = int(np.sum(front == 1))
    assert 1 <= taken <= 6 and np.all(front[6 - taken:] == 1) and np.all(front[:6 - taken] == 0)
