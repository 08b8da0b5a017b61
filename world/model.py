"""The world model: pymunk bodies + vehicle trackers + odometry noise, no I/O.

One circle body (radius 0.25 m) per UAV; pymunk resolves contacts, the vehicle model
(``vehicle.model``, world/vehicle.py) sets the velocity each physics step. Heading and altitude are
integrated here (pymunk works in the plane). Time is injected: ``step(dt)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from emulator.angles import wrap
from emulator.config import Scenario
from emulator.scene import Obstacle
from world import vehicle
from world.placement import place

UAV_COLLISION_TYPE = 1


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
        fl = scenario.flocking
        xy, yaw = place(n, scenario.swarm.placement, fl.d_des_m, fl.d_p_m,
                        np.random.default_rng(s_place), scenario.swarm.spacing_m,
                        scenario.swarm.jitter_m)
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

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        self.contacts += 1

    def _add_obstacle(self, obs: Obstacle) -> None:
        static = self.space.static_body
        if obs.is_circle:
            shape: pymunk.Shape = pymunk.Circle(static, obs.radius_m, obs.points[0])
        else:
            shape = pymunk.Poly(static, list(obs.points))
        shape.elasticity = 0.2
        self.space.add(shape)

    # --- state -------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return np.array([tuple(b.position) for b in self.bodies], dtype=float).reshape(-1, 2)

    def velocities(self) -> np.ndarray:
        return np.array([tuple(b.velocity) for b in self.bodies], dtype=float).reshape(-1, 2)

    def alive_ids(self) -> list[int]:
        return [i for i in self.ids if self.alive[i]]

    def remove(self, agent_id: int) -> None:
        """A lost UAV leaves the world (its body is removed from the space)."""
        if self.alive[agent_id]:
            self.alive[agent_id] = False
            body = self.bodies[agent_id]
            self.space.remove(body, *body.shapes)

    def note_odometry(self, agent_id: int, sample: OdomSample) -> None:
        """The odometry the agent was given this frame (after faults): its error is the
        offset between the agent's frame and the world's until the next one."""
        x, y = self.bodies[agent_id].position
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
        idx = np.nonzero(self.alive)[0]
        if idx.size:
            pos = self.positions()[idx]
            vel = self.velocities()[idx]
            new = self.vehicle.step(pos, vel, self.acc[idx], self.yaw[idx], self.z[idx],
                                    self.ref_xy[idx], self.ref_yaw[idx], self.ref_z[idx],
                                    self.wind + self.gust[idx], dt)
            new_vel = new.vel
            self.acc[idx] = new.acc
            self.yaw[idx] = new.yaw
            self.z[idx] = new.z
            bodies = self.bodies
            for i, v in zip(idx.tolist(), new_vel.tolist(), strict=True):
                bodies[i].velocity = v
        self.space.step(dt)

    # --- sensing -----------------------------------------------------------------------
    def odometry(self, agent_id: int) -> OdomSample:
        o = self.scenario.odometry
        rng = self.odom_rngs[agent_id]
        b = self.bodies[agent_id]
        x, y = b.position
        vx, vy = b.velocity
        noise = rng.normal(0.0, o.position_noise_m, 2) if o.position_noise_m > 0 else (0.0, 0.0)
        yaw_n = rng.normal(0.0, o.heading_noise_rad) if o.heading_noise_rad > 0 else 0.0
        v_n = rng.normal(0.0, o.velocity_noise_mps, 2) if o.velocity_noise_mps > 0 else (0.0, 0.0)
        bias = self.gnss_bias[agent_id]
        return OdomSample(x + bias[0] + noise[0], y + bias[1] + noise[1], float(self.z[agent_id]),
                          float(wrap(np.array(self.yaw[agent_id] + yaw_n))),
                          vx + v_n[0], vy + v_n[1])
