"""Native MuJoCo backend: `mujoco.rollout` over threads, for CPUs and as the reference.

Each terrain collider has its own window of static block boxes
(`scene.windowed_scene_xml(static=True)`), laid over the blocks around it at the start of
each chunk of a rollout (`chunk_time`, 0.25 s by default) and wide enough that the
collider cannot reach past it within a chunk. Every run has its own copy of one model
(kept between calls) holding its window positions and friction, so runs on different
terrains share one `mujoco.rollout` call.

Collisions are predefined geom pairs (each collider with the floor and with the boxes of
its own window) and nothing else: with every geom's contype/conaffinity 0, MuJoCo's
broadphase finds no body pairs and the narrow phase tests only these pairs, where the
bitmask filter would otherwise scan every world geom against every robot geom (1,584
pairs per step). The contacts are the same geom pairs with the same parameters (pair
friction is the geoms' max, set per run), so the physics is unchanged (docs/decisions.md).

Threads: a call's runs are cut into groups (`GROUPS_PER_THREAD` per worker thread), and
each worker takes the next group and runs all its chunks, re-laying its windows in numpy
between them. `mujoco.rollout` releases the GIL, so one group's numpy work overlaps
another's stepping, no barrier waits for the slowest thread after every chunk, and a
worker whose core is shared with another process simply takes fewer groups.

Fine grids (`emu_mjx.colliders`, chosen by the data): merged boxes use the same windows
with per-run box sizes; a height field is one field geom per run, moved over its tile.
"""

from __future__ import annotations

import copy
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
from mujoco import rollout

from emu_mjx.colliders import (
    box_windows,
    choose_representation,
    hfield_layout,
    hfield_stride,
    require_box_windows,
    unpin_geom_frame,
)
from emu_mjx.robot import RobotParams
from emu_mjx.scene import (
    PhysicsParams,
    boxes_scene_xml,
    collider_centres,
    collider_ids,
    collider_names,
    collider_offsets,
    hfield_scene_xml,
    window_positions,
    windowed_scene_xml,
)
from emu_mjx.sim import Backend, TerrainBatch, poses_from_qpos

__all__ = ["MODEL_COPY_BYTES", "NativeBackend"]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
# Memory the backend keeps per rollout of its largest call: one copy of the scene's
# MjModel each (`_run_models`; a run's own friction), 372 KB of resident memory per copy
# (500 copies of the small and of the sequence kinds' scenes; its mjModel buffer,
# model.nbuffer, is 133,187 B of that).
MODEL_COPY_BYTES = 370_000
GROUPS_PER_THREAD = 4  # groups of runs per worker thread and call (see NativeBackend._rollout)
MIN_GROUP = 4  # runs; smaller calls use fewer groups (the A* sends calls of 8 rollouts)


def _number_worker(local: threading.local, count) -> None:
    local.index = next(count)


class NativeBackend(Backend):
    """Batched rollouts on MuJoCo's C engine with a thread pool. Interface: `emu_mjx.sim`.

    Args:
      terrains: a sequence of `Terrain` or a `TerrainBatch`.
      robot, physics: robot and simulation parameters.
      nthread: worker threads (default: all cores).
      chunk_time: how often the windows are re-laid (s). Shorter chunks mean narrower
        windows (fewer geom pairs per step) but more rollout calls; see docs/decisions.md.
      representation: how the terrain collides, "auto" (chosen by the data), "blocks",
        "boxes" or "hfield" (`emu_mjx.colliders`); the choice is `self.representation`.
      hfield_cell: a height field's cell (m), rounded to a whole number of grid cells;
        None (the default, "auto"): about `colliders.HFIELD_PHYSICS_CELL` (2 cm) under a
        finer grid, the grid's own cell otherwise (`colliders.hfield_stride`). The grid's
        own cell (e.g. 0.01) asks for its exact field, about half as fast. The stride is
        `self.hfield_stride`; the sensors see the grid whatever it is.
    """

    def __init__(self, terrains, robot: RobotParams = RobotParams(), physics: PhysicsParams = PhysicsParams(),
                 nthread: int | None = None, chunk_time: float = 0.25, representation: str = "auto",
                 hfield_cell: float | None = None):
        self.robot = robot
        self.physics = physics
        self.terrains = terrains if isinstance(terrains, TerrainBatch) else TerrainBatch.from_terrains(terrains)
        self.nthread = int(nthread or os.cpu_count() or 1)
        self.chunk_steps = max(1, int(round(chunk_time / physics.timestep)))
        bw = self.terrains.block_width
        # A collider can travel at most twice the wheels' surface speed (slides, spins)
        # within a chunk; its window covers its radius plus that.
        travel = 2 * robot.max_wheel_speed * robot.wheel_radius * self.chunk_steps * physics.timestep
        tb = self.terrains
        self.representation = choose_representation(tb.blocks, tb.origins, bw, max(robot.collider_radii),
                                                    representation)
        self.half_widths = tuple(int(math.ceil((r + travel) / bw - 1e-9)) for r in robot.collider_radii)
        self._window_counts = tuple((2 * k + 1) ** 2 for k in self.half_widths)
        self._boxes = self._hfield = None
        if self.representation == "boxes":
            self._boxes = require_box_windows(tb.blocks, tb.origins, bw, max(robot.collider_radii) + travel)
            self._window_counts = (self._boxes.slots,) * len(self.half_widths)
        elif self.representation == "hfield":
            self.hfield_stride = hfield_stride(bw, hfield_cell)
            self._hfield = hfield_layout(tb.blocks, tb.origins, bw, self.hfield_stride)
            self._window_counts = (0,) * len(self.half_widths)
        self.model = self._compile(robot, physics, bw)
        self._collider_ids = collider_ids(self.model, robot)
        self._offsets = collider_offsets(self.model, self._collider_ids)
        self._window_slice = slice(0, 0)
        if self._hfield is None:
            w = np.array([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"win{c}_{n}")
                          for c, count in enumerate(self._window_counts) for n in range(count)])
            assert np.array_equal(w, np.arange(w[0], w[0] + len(w))), "window geoms are expected in one run"
            self._window_slice = slice(int(w[0]), int(w[0]) + len(w))
        # pair friction = max of the two geoms' (MuJoCo's mixing); the collider's sliding
        # friction is scaled per run
        g1, g2 = self.model.pair_geom1, self.model.pair_geom2  # the compiler may swap the two
        first = np.isin(g1, self._collider_ids)
        assert np.all(first != np.isin(g2, self._collider_ids)), "a pair must hold exactly one collider"
        self._pair_collider_friction = self.model.geom_friction[np.where(first, g1, g2), 0].copy()
        self._pair_terrain_friction = self.model.geom_friction[np.where(first, g2, g1), 0].copy()
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        # one single-threaded rollout object and MjData per worker thread (see _run_group)
        self._pools = [rollout.Rollout(nthread=0) for _ in range(self.nthread)]
        self._local = threading.local()  # .index: which of them the calling thread owns
        self._executor = None
        if self.nthread > 1:
            # (the initializer must not hold self: the worker threads keep it alive)
            self._executor = ThreadPoolExecutor(self.nthread, initializer=_number_worker,
                                                initargs=(self._local, iter(range(self.nthread))))
        n_steps = physics.action_steps
        cuts = sorted({0, physics.drive_steps, n_steps, *range(0, n_steps, self.chunk_steps)})
        self._cuts = [c for c in cuts if c <= n_steps]
        self._nstate = mujoco.mj_stateSize(self.model, _STATE)
        self._models: list[mujoco.MjModel] = []
        self._geom_pos: list[np.ndarray] = []
        self._geom_shape: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # size, rbound, aabb views
        m = self.model
        self._slices = {}
        off = 0
        for bit, size in [(mujoco.mjtState.mjSTATE_TIME, 1), (mujoco.mjtState.mjSTATE_QPOS, m.nq),
                          (mujoco.mjtState.mjSTATE_QVEL, m.nv), (mujoco.mjtState.mjSTATE_ACT, m.na),
                          (mujoco.mjtState.mjSTATE_PLUGIN, m.npluginstate)]:
            self._slices[bit] = slice(off, off + size)
            off += size
        assert off == self._nstate, "unexpected MuJoCo state layout"

    def _compile(self, robot: RobotParams, physics: PhysicsParams, bw: float) -> mujoco.MjModel:
        """The native scene with predefined collider-floor and collider-window pairs only
        (height field: collider-field pairs only)."""
        if self.representation == "blocks":
            xml = windowed_scene_xml(robot, physics, bw, self.half_widths, static=True)
        elif self.representation == "boxes":
            xml = boxes_scene_xml(robot, physics, bw, self._boxes.slots, static=True)
        else:
            h = self._hfield
            xml = hfield_scene_xml(robot, physics, h.nrow, h.ncol, h.size)
        spec = mujoco.MjSpec.from_string(xml)
        names = [spec.geoms[i].name for i in range(len(spec.geoms))]
        colliders = collider_names(robot)
        for g in spec.geoms:
            g.contype, g.conaffinity = 0, 0
        assert "floor" in names
        for c, count in enumerate(self._window_counts):
            if self._hfield is not None:
                spec.add_pair(geomname1=colliders[c], geomname2="terrain")
                continue
            spec.add_pair(geomname1=colliders[c], geomname2="floor")
            for n in range(count):
                spec.add_pair(geomname1=colliders[c], geomname2=f"win{c}_{n}")
        model = spec.compile()
        if self._hfield is not None:
            unpin_geom_frame(model, "terrain")
            model.hfield_data[:] = self._hfield.data
        return model

    def _run_models(self, friction_scale, terrain_index) -> list[mujoco.MjModel]:
        B = len(friction_scale)
        while len(self._models) < B:
            self._models.append(copy.copy(self.model))
            m = self._models[-1]
            self._geom_pos.append(m.geom_pos)  # a view, kept (a new one per access costs)
            self._geom_shape.append((m.geom_size, m.geom_rbound, m.geom_aabb))
        if self._hfield is not None:
            self._place_hfields(terrain_index)
        fc, ft = self._pair_collider_friction, self._pair_terrain_friction
        for b in range(B):
            f = np.maximum(fc * friction_scale[b], ft)
            pf = self._models[b].pair_friction
            pf[:, 0] = f
            pf[:, 1] = f
        return self._models[:B]

    def _place_hfields(self, terrain_index) -> None:
        """Put each run's height field where its terrain's tile lies over the terrain."""
        g = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "terrain")
        for b, k in enumerate(np.asarray(terrain_index).tolist()):
            self._geom_pos[b][g] = self._hfield.pos[k]

    def _lay_windows(self, geom_pos, geom_shape, terrain_index, qpos) -> None:
        """Lay each run's collider windows over the blocks (or merged boxes) around its
        colliders (B runs; geom_pos, geom_shape: views of the runs' models)."""
        if self._hfield is not None:
            return
        tb = self.terrains
        k = np.asarray(terrain_index)
        centres = collider_centres(qpos, self._offsets)
        w = self._window_slice
        if self._boxes is None:
            pos = window_positions(centres, tb.blocks[k], tb.origins[k], tb.block_width, self.half_widths)
            for b, gp in enumerate(geom_pos):
                gp[w] = pos[b]
            return
        bx = self._boxes
        pos, size = box_windows(centres, bx.geoms, bx.table, tb.origins, k, tb.block_width)
        for b, gp in enumerate(geom_pos):
            gsize, rbound, aabb = geom_shape[b]
            gp[w] = pos[b]
            gsize[w] = size[b]
            rbound[w] = np.linalg.norm(size[b], axis=1)
            aabb[w, 3:] = size[b]

    def _run_group(self, models, geom_pos, geom_shape, terrain_index, state, targets, record: bool):
        """All chunks of one group of runs on the calling worker thread (its own rollout
        object and MjData; `mujoco.rollout` releases the GIL, so one group's numpy work
        overlaps the other groups' stepping)."""
        g = getattr(self._local, "index", 0)  # 0 on the calling thread when nthread == 1
        B = state.shape[0]
        qs = self._slices[mujoco.mjtState.mjSTATE_QPOS]
        n_drive = self.physics.drive_steps
        spec = int(mujoco.mjtState.mjSTATE_CTRL)
        traj = []
        for t0, t1 in zip(self._cuts[:-1], self._cuts[1:]):
            control = np.zeros((B, t1 - t0, 4))
            if t0 < n_drive:
                control[:, :, 0::2] = targets[:, None, 0:1]
                control[:, :, 1::2] = targets[:, None, 1:2]
            self._lay_windows(geom_pos, geom_shape, terrain_index, state[:, qs])
            out = np.empty((B, t1 - t0, self._nstate))
            self._pools[g].rollout(models, [self._datas[g]], state, control, control_spec=spec, skip_checks=True,
                                   nstep=t1 - t0, state=out)
            state = np.ascontiguousarray(out[:, -1])
            if record:
                traj.append(out[:, :, qs])
        return state, (np.concatenate(traj, 1) if record else None)

    def _rollout(self, terrain_index, qpos0, qvel0, targets, friction_scale, record_every):
        B = qpos0.shape[0]
        k = np.asarray(terrain_index)
        models = self._run_models(friction_scale, k)
        qs, vs = self._slices[mujoco.mjtState.mjSTATE_QPOS], self._slices[mujoco.mjtState.mjSTATE_QVEL]
        state = np.zeros((B, self._nstate))
        state[:, qs] = qpos0
        state[:, vs] = qvel0
        # contiguous groups of runs, GROUPS_PER_THREAD per worker thread, taken by
        # whichever worker is free (balance when another process shares a core)
        G = 1 if self._executor is None else max(1, min(self.nthread * GROUPS_PER_THREAD, B // MIN_GROUP))
        edges = np.linspace(0, B, G + 1).astype(int)
        args = [(models[a:b], self._geom_pos[a:b], self._geom_shape[a:b], k[a:b], state[a:b], targets[a:b],
                 bool(record_every))
                for a, b in zip(edges[:-1], edges[1:])]
        if self._executor is None:
            parts = [self._run_group(*a) for a in args]
        else:
            parts = list(self._executor.map(lambda a: self._run_group(*a), args))
        state = np.concatenate([p[0] for p in parts])
        qpos_traj = np.concatenate([p[1] for p in parts]) if record_every else None
        traj = None
        if record_every:
            traj = poses_from_qpos(qpos_traj[:, record_every - 1 :: record_every])[0]
        return state[:, qs], state[:, vs], traj

