"""MJX backend: thousands of teleported atomic-action rollouts in one jitted, vmapped call.

Terrain per rollout is data, not model: each rollout gathers its block grid from the
stacked `TerrainBatch` and, before every physics step, re-places the mocap windows of
boxes under its colliders (see `emu_mjx.scene`). Per-run friction enters through a
batched ``geom_friction`` (vmap over that model field only); motor gains scale the wheel
speed targets.

Fine grids (`emu_mjx.colliders`): with merged boxes the window boxes also get per-step
sizes (a batched ``geom_size``), looked up from one table shared by every run; with a
height field every run shares one field of all terrains' tiles and moves the field geom
over its own tile (a per-run ``geom_pos``), and spheres meet it through
`emu_mjx.mjx_collision.hfield_sphere_contacts`, one contact per penetrating prism as in
native MuJoCo.

Other terrains, same program: on blocks the stacked grids are arguments of the compiled
rollout, not part of it, so `MjxBackend.with_terrains` gives a backend over other terrains
of the same stacked shape and block width that runs the compiled programs of this one (a
planner that builds a terrain each cycle keeps one backend; `cloning.evaluate.MapAStar`).
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from emu_mjx.colliders import (
    box_windows,
    choose_representation,
    hfield_layout,
    hfield_stride,
    require_box_windows,
    unpin_geom_frame,
)
from emu_mjx.compiled import CompiledCache
from emu_mjx.mjx_collision import HFIELD_CONTACTS, require_pinned_mjx, traced_physics
from emu_mjx.robot import RobotParams
from emu_mjx.scene import (
    PhysicsParams,
    boxes_scene_xml,
    collider_centres,
    collider_ids,
    collider_offsets,
    hfield_scene_xml,
    window_half_width,
    window_positions,
    windowed_scene_xml,
)
from emu_mjx.sim import Backend, TerrainBatch, padded_batch, poses_from_qpos

__all__ = ["MjxBackend"]


def drive_and_settle(place, d, targets, n_drive: int, n_steps: int, record_every: int):
    """One atomic action of one robot: n_steps physics steps, the wheels at ``targets`` (2,)
    (left, right rad/s) for the first n_drive, braked after. ``place(d) -> (model, data)``
    puts the terrain's colliders where the robot is before each step. Returns (qpos (11,),
    qvel (10,), poses (n_steps // record_every, 3) or None)."""
    drive = jnp.stack([targets[0], targets[1], targets[0], targets[1]])

    def step(d, t):
        ms, d = place(d)
        d = mjx.step(ms, d.replace(ctrl=jnp.where(t < n_drive, drive, 0.0)))
        return d, (poses_from_qpos(d.qpos, jnp)[0] if record_every else None)

    d, poses = jax.lax.scan(step, d, jnp.arange(n_steps))
    return d.qpos, d.qvel, (poses[record_every - 1 :: record_every] if record_every else None)


class MjxBackend(Backend):
    """Batched rollouts on MJX (GPU or CPU). See `emu_mjx.sim` for the interface.

    Args:
      terrains: the terrains runs may use (a sequence of `Terrain`, or a `TerrainBatch`).
      robot, physics: robot and simulation parameters (static).
      representation: "auto", "blocks", "boxes" or "hfield" (`emu_mjx.colliders`; the
        choice is `self.representation`, the same as the native backend's for the same
        terrains). On a height field each sphere keeps its HFIELD_CONTACTS deepest prism
        contacts and the solver the 2 x HFIELD_CONTACTS deepest of all, whatever
        `PhysicsParams.max_contacts` says.
      hfield_cell: the height field's cell (m), as `NativeBackend`'s (None, "auto":
        about 2 cm under a finer grid; `colliders.hfield_stride`, one rule for both).
    """

    def __init__(self, terrains, robot: RobotParams = RobotParams(), physics: PhysicsParams = PhysicsParams(),
                 representation: str = "auto", hfield_cell: float | None = None):
        require_pinned_mjx()  # refuse an unpinned mujoco-mjx here, not at the first rollout
        self.robot = robot
        self.physics = physics
        self.terrains = terrains if isinstance(terrains, TerrainBatch) else TerrainBatch.from_terrains(terrains)
        bw = self.terrains.block_width
        tb = self.terrains
        self.representation = choose_representation(tb.blocks, tb.origins, bw, max(robot.collider_radii),
                                                    representation)
        self._terrain_args = ()
        if self.representation == "blocks":
            self.mj_model = mujoco.MjModel.from_xml_string(windowed_scene_xml(robot, physics, bw))
        elif self.representation == "boxes":
            boxes = require_box_windows(tb.blocks, tb.origins, bw, max(robot.collider_radii))
            self.mj_model = mujoco.MjModel.from_xml_string(boxes_scene_xml(robot, physics, bw, boxes.slots))
            self._terrain_args = tuple(jnp.asarray(a, t) for a, t in ((boxes.geoms, _float()), (boxes.table, jnp.int32)))
        else:
            self.hfield_stride = hfield_stride(bw, hfield_cell)
            h = hfield_layout(tb.blocks, tb.origins, bw, self.hfield_stride)
            field_physics = dataclasses.replace(physics, max_contacts=2 * HFIELD_CONTACTS)
            self.mj_model = mujoco.MjModel.from_xml_string(hfield_scene_xml(robot, field_physics, h.nrow, h.ncol,
                                                                            h.size))
            unpin_geom_frame(self.mj_model, "terrain")
            self.mj_model.hfield_data[:] = h.data
            self._terrain_args = (jnp.asarray(h.pos, _float()),)
        self.model = mjx.put_model(self.mj_model)
        self._collider_ids = collider_ids(self.mj_model, robot)
        self._offsets = collider_offsets(self.mj_model, self._collider_ids)
        self._half_widths = tuple(window_half_width(r, bw) for r in robot.collider_radii)
        self._blocks = jnp.asarray(self.terrains.blocks, _float())
        self._origins = jnp.asarray(self.terrains.origins, _float())
        self._compiled_fns = CompiledCache(max_size=4)  # one rollout program per record_every

    def with_terrains(self, terrains) -> "MjxBackend":
        """This backend over other terrains, sharing its model and compiled programs: no new
        trace or compile for batch sizes this one (or another backend from it) has run.

        Only on the "blocks" representation (merged boxes and height fields bake tables
        built from the terrains into the model), and `terrains` (a sequence of `Terrain`
        or a `TerrainBatch`) must stack to this backend's shape (T, ny, nx) and block
        width (pad smaller grids with floor, 0 m: off-grid is floor in the physics too);
        ValueError otherwise. Everything the terrains decide is the new ones': the block
        grids and origins the rollouts read, and `terrains` (teleport heights, extents,
        corridors, starts, goal lines).
        """
        if self.representation != "blocks":
            raise ValueError(f"with_terrains: only the 'blocks' representation takes its terrains as arguments; "
                             f"this backend is {self.representation!r} (build a new backend)")
        tb = terrains if isinstance(terrains, TerrainBatch) else TerrainBatch.from_terrains(terrains)
        if tb.block_width != self.terrains.block_width:
            raise ValueError(f"with_terrains: block_width {tb.block_width!r} m; this backend's is "
                             f"{self.terrains.block_width!r} m (the model's windows are sized by it)")
        if tb.blocks.shape != self.terrains.blocks.shape:
            raise ValueError(f"with_terrains: terrains stack to {tb.blocks.shape} (T, ny, nx); this backend's are "
                             f"{self.terrains.blocks.shape} (pad the grids with floor, 0 m, to that shape)")
        new = copy.copy(self)  # shares model, mj_model, colliders and _compiled_fns
        new.terrains = tb
        new._blocks = jnp.asarray(tb.blocks, self._blocks.dtype)
        new._origins = jnp.asarray(tb.origins, self._origins.dtype)
        return new

    def _compiled(self, record_every: int):
        return self._compiled_fns.get(int(record_every), lambda r: jax.jit(self._make_rollout(r)))

    def action_terrains(self):
        """The per-terrain arrays `action_fn`'s first argument is one slice of (leading axis
        T, one entry per terrain): the block grids (T, ny, nx); for merged boxes a tuple
        (boxes (T, R + 1, 6), window table (T, ny, nx, S)); for a height field a tuple
        (field position (T, 3),)."""
        return self._blocks if self.representation == "blocks" else self._terrain_args

    def action_fn(self, record_every: int = 0):
        """The pure one-robot rollout, for use inside other JAX programs (vmap, scan, jit):
        f(terrain, origin (2,), qpos0 (11,), qvel0 (10,), targets (2,) rad/s,
        friction_scale ()) -> (qpos (11,), qvel (10,), trajectory (T, 3) or None), with
        `terrain` one terrain's slice of `action_terrains()` (blocks: its grid (ny, nx))."""
        if self.representation == "blocks":
            return self._make_one(record_every)
        one = self._make_one_fine(record_every)

        def single(terrain, origin, qpos0, qvel0, targets, friction_scale):
            stacked = jax.tree.map(lambda a: a[None], terrain)
            return one(stacked, origin[None], jnp.int32(0), qpos0, qvel0, targets, friction_scale)

        return single

    def _make_one(self, record_every: int):
        m = self.model
        physics = self.physics
        bw = self.terrains.block_width
        offsets = jnp.asarray(self._offsets)
        half_widths = self._half_widths
        n_drive, n_steps = physics.drive_steps, physics.action_steps
        cids = jnp.asarray(self._collider_ids)
        base_friction = m.geom_friction

        def one(blocks, origin, qpos0, qvel0, targets, friction_scale):
            # This body runs while JAX traces it (each retrace too): the exact sphere-box
            # contact is in MJX's collision table exactly then, and for this thread only.
            with traced_physics():
                friction = base_friction.at[cids, 0].multiply(friction_scale)
                mr = m.replace(geom_friction=friction)
                d = mjx.make_data(mr).replace(qpos=qpos0, qvel=qvel0)

                def place(d):
                    centres = collider_centres(d.qpos, offsets, jnp)
                    return mr, d.replace(mocap_pos=window_positions(centres, blocks, origin, bw, half_widths, jnp))

                return drive_and_settle(place, d, targets, n_drive, n_steps, record_every)

        return one

    def _make_one_fine(self, record_every: int):
        """The one-robot rollout on merged boxes or the height field: f(terrain (stacked as
        `action_terrains()`), origins (T, 2), k (), qpos0 (11,), qvel0 (10,), targets (2,),
        friction_scale ()); runs index the shared tables with k, not copies of them."""
        m = self.model
        physics = self.physics
        bw = self.terrains.block_width
        offsets = jnp.asarray(self._offsets)
        n_drive, n_steps = physics.drive_steps, physics.action_steps
        cids = jnp.asarray(self._collider_ids)
        base_friction = m.geom_friction
        boxes = self.representation == "boxes"
        mj = self.mj_model
        # the window boxes: one geom on each mocap body, in mocap order
        mocap_bodies = np.flatnonzero(mj.body_mocapid >= 0)[np.argsort(mj.body_mocapid[mj.body_mocapid >= 0])]
        win_ids = jnp.asarray(mj.body_geomadr[mocap_bodies], jnp.int32)
        field = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "terrain")

        def one(terrain, origins, k, qpos0, qvel0, targets, friction_scale):
            with traced_physics():  # as in _make_one
                mr = m.replace(geom_friction=base_friction.at[cids, 0].multiply(friction_scale))
                if not boxes:
                    mr = mr.replace(geom_pos=mr.geom_pos.at[field].set(terrain[0][k]))
                d = mjx.make_data(mr).replace(qpos=qpos0, qvel=qvel0)

                def place(d):
                    if not boxes:  # the height field was placed once, above
                        return mr, d
                    centres = collider_centres(d.qpos, offsets, jnp)
                    pos, size = box_windows(centres[None], *terrain, origins, k[None], bw, jnp)
                    return mr.replace(geom_size=mr.geom_size.at[win_ids].set(size[0])), d.replace(mocap_pos=pos[0])

                return drive_and_settle(place, d, targets, n_drive, n_steps, record_every)

        return one

    def _make_rollout(self, record_every: int):
        if self.representation != "blocks":
            return jax.vmap(self._make_one_fine(record_every), in_axes=(None, None, 0, 0, 0, 0, 0))
        one = self._make_one(record_every)

        def batched(all_blocks, all_origins, terrain_index, qpos0, qvel0, targets, friction_scale):
            return jax.vmap(one)(all_blocks[terrain_index], all_origins[terrain_index], qpos0, qvel0,
                                 targets, friction_scale)

        return batched

    def _rollout(self, terrain_index, qpos0, qvel0, targets, friction_scale, record_every):
        # Pad the batch to a bucket size so callers whose batch shrinks (episodes that
        # finish, A* frontiers) reuse a few compiled shapes instead of compiling each.
        B = len(qpos0)
        P = padded_batch(B)
        pad = lambda a: np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[:1], P - B, 0)]) if P > B else a  # noqa: E731
        fn = self._compiled(int(record_every))
        f = _float()
        terrain = (self._blocks, self._origins) if self.representation == "blocks" else (self._terrain_args,
                                                                                         self._origins)
        qpos, qvel, traj = fn(
            *terrain,
            jnp.asarray(pad(terrain_index), jnp.int32),
            jnp.asarray(pad(qpos0), f),
            jnp.asarray(pad(qvel0), f),
            jnp.asarray(pad(targets), f),
            jnp.asarray(pad(friction_scale), f),
        )
        return np.asarray(qpos)[:B], np.asarray(qvel)[:B], None if traj is None else np.asarray(traj)[:B]


def _float():
    """JAX's default float type (float64 only when the user enabled jax_enable_x64)."""
    return jnp.zeros(()).dtype
