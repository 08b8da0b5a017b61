"""The world model: pymunk bodies + vehicle trackers + odometry noise, no I/O.

One circle body (radius 0.25 m) per UAV; pymunk resolves contacts, the vehicle model
(``vehicle.model``, world/vehicle.py) sets the velocity each physics step. Heading and altitude are
integrated here (pymunk works in the plane). Time is injected: ``step(dt)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk

from emulator.angles import wrap
from emulator.config import Scenario
from emulator.scene import Obstacle
from world import vehicle
from world.placement import scenario_starts

UAV_COLLISION_TYPE = 1
OBSTACLE_COLLISION_TYPE = 2


class _BatchIO:
    """Every live body's position and velocity read in one call, and their velocities set
    in one (``pymunk.batch``). Per body, pymunk's accessors cost 3-4 us each (a Vec2d and
    a property each way); at 100 UAVs that was 0.8 ms of every 10 ms physics step.
    ``pymunk.batch`` is marked experimental, so :meth:`make` checks it against the
    per-body accessors, bit for bit, and gives None (the per-body path) if it is missing
    or disagrees. The space may hold bodies that are not UAVs (pymunk adds its static
    body once an obstacle is attached to it): their records are kept as read."""

    def __init__(self, space: pymunk.Space, bodies: list[pymunk.Body]) -> None:
        from pymunk import batch

        self._batch = batch
        self.space = space
        self._get = batch.Buffer()
        self._get_fields = (batch.BodyFields.BODY_ID | batch.BodyFields.POSITION
                            | batch.BodyFields.VELOCITY)
        self._set_fields = batch.BodyFields.VELOCITY
        self._row_of = {b.id: i for i, b in enumerate(bodies)}
        self._ids = b""
        self._ours = np.zeros(0, dtype=bool)  # which records are UAVs
        self._rows = np.zeros(0, dtype=np.intp)  # their body indices, in record order
        self._out: Any = None  # a buffer given our array (never read into), and the array
        self._out_vel = np.zeros((0, 2))

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, state): the UAVs' body indices in the space's own record order (it
        changes when a body is removed), and their (x, y, vx, vy) in a (m, 4) array."""
        buf = self._get
        buf.clear()
        self._batch.get_space_bodies(self.space, self._get_fields, buf)
        ids = bytes(buf.int_buf())
        if ids != self._ids:
            row_of = self._row_of
            rows = [row_of.get(i, -1) for i in np.frombuffer(ids, dtype=np.uintp).tolist()]
            self._ours = np.array([r >= 0 for r in rows], dtype=bool)
            self._rows = np.array([r for r in rows if r >= 0], dtype=np.intp)
            self._out_vel = np.zeros((len(rows), 2), dtype=np.float64)
            self._out = self._batch.Buffer()
            self._out.set_float_buf(self._out_vel.reshape(-1))
            self._ids = ids
        state = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 4)
        self._out_vel[:] = state[:, 2:]  # what a record not ours is set back to
        return self._rows, state[self._ours]

    def set_velocities(self, vel: np.ndarray) -> None:
        """Set the UAVs' velocities from ``vel`` (m, 2), rows in :meth:`read`'s order; the
        other records get the velocities last read."""
        self._out_vel[self._ours] = vel
        self._batch.set_space_bodies(self.space, self._set_fields, self._out)

    @classmethod
    def make(cls, space: pymunk.Space, bodies: list[pymunk.Body]) -> _BatchIO | None:
        """A checked batch reader/writer of ``bodies`` (all in ``space``), or None."""
        try:
            io = cls(space, bodies)
            rows, state = io.read()
            if sorted(rows.tolist()) != list(range(len(bodies))):
                return None
            want = np.array([(*b.position, *b.velocity) for b in bodies], dtype=float)
            if want[rows].tobytes() != state.tobytes():
                return None
            old = [tuple(b.velocity) for b in bodies]
            theirs = io._out_vel[~io._ours].tobytes()  # records not ours (a static body)
            probe = np.column_stack([rows + 0.5, -(rows + 0.25)]).astype(float)
            io.set_velocities(probe)
            got = np.array([tuple(bodies[r].velocity) for r in rows.tolist()], dtype=float)
            io.read()
            kept = io._out_vel[~io._ours].tobytes() == theirs
            for b, v in zip(bodies, old, strict=True):
                b.velocity = v
            if got.tobytes() != probe.tobytes() or not kept:
                return None
            return io
        except Exception:  # an API that moved (pymunk.batch is experimental): per body
            return None


@dataclass(frozen=True)
class OdomSample:
    """What the agent's state estimator reports (world frame, m, rad, m/s)."""

    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float


class WorldModel:
    """State of every UAV; ``ids`` are kept in ascending order so every loop is deterministic."""

    def __init__(self, scenario: Scenario, seed: np.random.SeedSequence) -> None:
        self.scenario = scenario
        n = scenario.swarm.n
        s_place, s_odom = seed.spawn(2)
        self.ids: list[int] = list(range(n))
        v = scenario.vehicle
        self.vehicle = vehicle.VEHICLE_MODELS.get(v.model).from_config(v)
        xy, yaw = scenario_starts(scenario, s_place)
        self.initial_xy = xy.copy()
        self.yaw = yaw.astype(float)
        self.z = np.zeros(n)
        self.acc = np.zeros((n, 2))
        self.ref_xy = xy.copy()
        self.ref_z = np.zeros(n)
        self.ref_yaw = yaw.astype(float).copy()
        self.wind = np.array(scenario.world.wind_mps, dtype=float)
        self.gust = np.zeros((n, 2))  # per-UAV wind on top (wind faults, world/faults.py)
        self.odom_rngs = [np.random.default_rng(s) for s in s_odom.spawn(n)]
        o = scenario.odometry
        self.gnss_bias = np.array([r.normal(0.0, o.position_bias_m, 2) if o.position_bias_m > 0
                                   else np.zeros(2) for r in self.odom_rngs])
        # how far each UAV's last published odometry was from the truth (GNSS bias, noise,
        # faults): its autopilot steers that estimate, not the truth, onto the reference
        self.est_err = np.zeros((n, 2))
        self.alive = np.ones(n, dtype=bool)
        self.contacts = 0
        self.obstacle_contacts = 0  # UAV-obstacle contacts begun (100 Hz)

        self.space = pymunk.Space()
        self.space.iterations = 10
        self.bodies: list[pymunk.Body] = []
        for i in range(n):
            body = pymunk.Body(v.mass_kg, math.inf)
            body.position = (float(xy[i, 0]), float(xy[i, 1]))
            shape = pymunk.Circle(body, v.radius_m)
            shape.collision_type = UAV_COLLISION_TYPE
            shape.elasticity = 0.2
            shape.friction = 0.0
            self.space.add(body, shape)
            self.bodies.append(body)
        for obs in scenario.world.obstacles:
            self._add_obstacle(obs)
        self.space.on_collision(UAV_COLLISION_TYPE, UAV_COLLISION_TYPE, begin=self._on_contact)
        # a UAV touching an obstacle: counted apart (a review: a run that scraped one for
        # 3.8 s reported no contact); the callback only counts, the physics is the same
        self.space.on_collision(UAV_COLLISION_TYPE, OBSTACLE_COLLISION_TYPE,
                                begin=self._on_obstacle_contact)
        # every body's (x, y, vx, vy): read at each physics step, and once between steps
        # when first asked (positions, velocities, odometry)
        self._state = np.array([(*b.position, *b.velocity) for b in self.bodies],
                               dtype=float).reshape(-1, 4)
        self._fresh = False
        self._rows = np.arange(n, dtype=np.intp)  # the batch's record order (body indices)
        self._batch = _BatchIO.make(self.space, self.bodies)

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        self.contacts += 1

    def _on_obstacle_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space,
                             data: object) -> None:
        self.obstacle_contacts += 1

    def _add_obstacle(self, obs: Obstacle) -> None:
        static = self.space.static_body
        if obs.is_circle:
            shapes: list[pymunk.Shape] = [pymunk.Circle(static, obs.radius_m, obs.points[0])]
        elif obs.convex:
            shapes = [pymunk.Poly(static, list(obs.points))]
        else:
            # pymunk.Poly takes the points' convex hull: a concave obstacle collided as its
            # hull while it occludes as given (a review); its edges, as walls, are its shape
            shapes = [pymunk.Segment(static, a, b, 0.0) for a, b in obs.edges()]
        for shape in shapes:
            shape.elasticity = 0.2
            shape.collision_type = OBSTACLE_COLLISION_TYPE
            self.space.add(shape)

    # --- state -------------------------------------------------------------------------
    def _refresh(self) -> np.ndarray:
        """``_state`` as the bodies hold it now (a removed body keeps its last values)."""
        if not self._fresh:
            if self._batch is not None:
                self._rows, state = self._batch.read()
                self._state[self._rows] = state
            else:
                st, bodies = self._state, self.bodies
                for i in np.nonzero(self.alive)[0].tolist():
                    b = bodies[i]
                    st[i] = (*b.position, *b.velocity)
            self._fresh = True
        return self._state

    def positions(self) -> np.ndarray:
        return self._refresh()[:, :2].copy()

    def velocities(self) -> np.ndarray:
        return self._refresh()[:, 2:].copy()

    def alive_ids(self) -> list[int]:
        return [i for i in self.ids if self.alive[i]]

    def remove(self, agent_id: int) -> None:
        """A lost UAV leaves the world (its body is removed from the space)."""
        if self.alive[agent_id]:
            self._refresh()  # its row keeps what the body holds as it leaves
            self.alive[agent_id] = False
            self._fresh = False  # the space's record order changes
            body = self.bodies[agent_id]
            self.space.remove(body, *body.shapes)

    def note_odometry(self, agent_id: int, sample: OdomSample) -> None:
        """The odometry the agent was given this frame (after faults): its error is the
        offset between the agent's frame and the world's until the next one."""
        x, y = self._refresh()[agent_id, :2].tolist()
        self.est_err[agent_id] = (sample.x - x, sample.y - y)

    def set_reference(self, agent_id: int, x: float, y: float, z: float, yaw: float,
                      world_frame: bool = False) -> None:
        """A reference in the agent's own frame (its odometry's). Its position controller
        brings its *estimate* there, so the body goes to the reference minus the estimate's
        error: a biased GNSS shifts where the UAV flies, it does not make it drift (a
        reference applied in the world frame would re-add the bias at every control step).
        ``world_frame``: a reference in the world's frame (the world's own, e.g. a crash)."""
        err = self.est_err[agent_id] if not world_frame else (0.0, 0.0)
        self.ref_xy[agent_id] = (x - err[0], y - err[1])
        self.ref_z[agent_id] = z
        self.ref_yaw[agent_id] = yaw

    # --- dynamics ------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance physics by ``dt`` seconds (one tracker + pymunk step)."""
        self._fresh = False  # a step reads the bodies as they are (a body set from outside)
        if (len(self.z) <= vehicle.SCALAR_MAX_N and type(self.vehicle) is vehicle.TrackerModel
                and self.alive.all()):
            return self._step_all(dt)
        idx = np.nonzero(self.alive)[0]
        if idx.size:
            state = self._refresh()[idx]
            pos = state[:, :2]
            vel = state[:, 2:]
            new = self.vehicle.step(pos, vel, self.acc[idx], self.yaw[idx], self.z[idx],
                                    self.ref_xy[idx], self.ref_yaw[idx], self.ref_z[idx],
                                    self.wind + self.gust[idx], dt)
            new_vel = new.vel
            self.acc[idx] = new.acc
            self.yaw[idx] = new.yaw
            self.z[idx] = new.z
            if self._batch is not None:
                by_row = np.empty_like(self._state[:, 2:])
                by_row[idx] = new_vel
                self._batch.set_velocities(by_row[self._rows])
            else:
                bodies = self.bodies
                for i, v in zip(idx.tolist(), new_vel.tolist(), strict=True):
                    bodies[i].velocity = v
        self.space.step(dt)
        self._fresh = False

    def _step_all(self, dt: float) -> None:
        """:meth:`step` of a small swarm with every UAV alive, the tracker on floats: the
        same operations on the whole arrays instead of their live rows (the float path
        reads its inputs into lists first, so it is given the arrays themselves). At 4
        UAVs a step's gathers and scatters of the rows were ~a quarter of it."""
        state = self._refresh()
        new = self.vehicle.step(state[:, :2], state[:, 2:], self.acc, self.yaw, self.z,
                                self.ref_xy, self.ref_yaw, self.ref_z, self.wind + self.gust, dt)
        self.acc[:] = new.acc
        self.yaw[:] = new.yaw
        self.z[:] = new.z
        if self._batch is not None:
            self._batch.set_velocities(new.vel[self._rows])
        else:
            for body, v in zip(self.bodies, new.vel.tolist(), strict=True):
                body.velocity = v
        self.space.step(dt)
        self._fresh = False

    # --- sensing -----------------------------------------------------------------------
    def odometry(self, agent_id: int) -> OdomSample:
        o = self.scenario.odometry
        rng = self.odom_rngs[agent_id]
        x, y, vx, vy = self._refresh()[agent_id].tolist()
        noise = rng.normal(0.0, o.position_noise_m, 2) if o.position_noise_m > 0 else (0.0, 0.0)
        yaw_n = rng.normal(0.0, o.heading_noise_rad) if o.heading_noise_rad > 0 else 0.0
        v_n = rng.normal(0.0, o.velocity_noise_mps, 2) if o.velocity_noise_mps > 0 else (0.0, 0.0)
        bias = self.gnss_bias[agent_id]
        return OdomSample(x + bias[0] + noise[0], y + bias[1] + noise[1], float(self.z[agent_id]),
                          float(wrap(np.array(self.yaw[agent_id] + yaw_n))),
                          vx + v_n[0], vy + v_n[1])
