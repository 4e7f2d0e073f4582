"""``pih``: the hole sits off-centre in a block whose outline does not tell where."""

import numpy as np
import pytest

from tacimag.sim import make
from tacimag.sim.tasks.pih import BLOCK_HALF, HOLE_HALF, HOLE_OFFSET


@pytest.fixture(scope="module")
def env():
    e = make("pih", render_cameras=False)
    yield e
    e.close()


def _walls(env):
    m = env.model
    ids = [m.geom(f"hole_wall{i}").id for i in range(4)]
    return m.geom_pos[ids].copy(), m.geom_size[ids].copy()


def _block_extent(pos, size):
    """(min_xy, max_xy) of the four walls, in the hole's frame (m)."""
    return (pos[:, :2] - size[:, :2]).min(0), (pos[:, :2] + size[:, :2]).max(0)


def test_block_is_80mm_and_the_hole_is_off_centre(env):
    centres = []
    for seed in range(8):
        env.reset(seed=seed)
        pos, size = _walls(env)
        lo, hi = _block_extent(pos, size)
        np.testing.assert_allclose(hi - lo, 2 * BLOCK_HALF, atol=1e-9)
        centre = (lo + hi) / 2  # the block's centre, relative to the hole
        assert np.all(np.abs(centre) <= HOLE_OFFSET + 1e-9)
        centres.append(centre)
        # the opening between the walls is the 12.8 mm hole, at the hole's frame origin
        assert pos[0, 0] - size[0, 0] == pytest.approx(HOLE_HALF)
        assert pos[1, 0] + size[1, 0] == pytest.approx(-HOLE_HALF)
        assert pos[2, 1] - size[2, 1] == pytest.approx(HOLE_HALF)
        assert pos[3, 1] + size[3, 1] == pytest.approx(-HOLE_HALF)
        # the broad phase sees the walls' new sizes
        ids = [env.model.geom(f"hole_wall{i}").id for i in range(4)]
        np.testing.assert_allclose(env.model.geom_rbound[ids], np.linalg.norm(size, axis=1))
    assert np.std(np.array(centres), axis=0).min() > 0.003  # varies from episode to episode


def _peg_wall_contacts(env, bottom_xyz) -> int:
    """Contacts between the peg, placed upright with its bottom at ``bottom_xyz``, and
    the hole's walls."""
    import mujoco

    from tacimag.sim.tasks.pih import PEG_HALF_LENGTH

    m, d = env.model, env.data
    qadr = m.jnt_qposadr[m.joint("peg").id]
    d.qpos[qadr:qadr + 7] = [*(np.asarray(bottom_xyz) + [0, 0, PEG_HALF_LENGTH]), 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    peg = m.geom("peg").id
    walls = {m.geom(f"hole_wall{i}").id for i in range(4)}
    return sum(1 for c in d.contact[:d.ncon]
               if {c.geom1, c.geom2} & {peg} and {c.geom1, c.geom2} & walls)


def test_the_walls_collide_where_they_are_placed(env):
    """1 mm below the rim a peg 14 mm off the hole's axis is in the (moved) walls; on
    the axis it is in the hole, free."""
    for seed in range(4):
        env.reset(seed=seed)
        hole = env.task.hole_bottom(env)
        for axis in (0, 1):
            off = np.zeros(3)
            off[axis] = 0.014
            assert _peg_wall_contacts(env, hole + off + [0, 0, 0.019]) > 0
            assert _peg_wall_contacts(env, hole - off + [0, 0, 0.019]) > 0
        assert _peg_wall_contacts(env, hole + [0, 0, 0.019]) == 0
        # the block's moved outline: a peg (6 mm half-width) 5 mm past an edge still
        # overlaps it by 1 mm, 7 mm past it is clear of it
        lo, hi = _block_extent(*_walls(env))
        for axis in (0, 1):
            for edge, sign in ((hi[axis], 1), (lo[axis], -1)):
                for past, touching in ((0.005, True), (0.007, False)):
                    at = hole + [0, 0, 0.019]
                    at[axis] += edge + sign * past
                    assert (_peg_wall_contacts(env, at) > 0) == touching
