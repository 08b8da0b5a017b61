"""The per-UAV stack without I/O: mission state machine, neighbour table, 5 Hz control.

``AgentStack.step(odom, rx_payloads, uvdar)`` is called once per world frame with the
inputs stamped for that frame and returns the frame's one output message: the
reference and the radio transmissions (``Ref.payloads``). It does not know whether the
run is lockstep or realtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent import flocking
from emulator.config import Scenario
from emulator.mission import PHASE_OF
from emulator.protocol import DropCounter, Odom, Pose, Ref, Uvdar, try_decode


@dataclass
class Neighbour:
    pose: Pose
    received_t: float  # sim time of the frame it arrived in


@dataclass
class AgentStack:
    agent_id: int
    scenario: Scenario
    drops: DropCounter = field(default_factory=DropCounter)
    state: str = "idle"
    neighbours: dict[int, Neighbour] = field(default_factory=dict)
    detections: tuple = ()
    detections_t: float = -1.0
    eta_s: float = 0.0
    h_v: float = 0.0
    eta_hold: float = 0.0
    hold_xy: tuple[float, float] = (0.0, 0.0)
    ref: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    seq: int = 0
    last_used: int = 0
    late_steps: int = 0  # set by the node: frames stepped without an announced input
    skipped_steps: int = 0  # set by the node: control frames never stepped
    _control_every: int = 0
    _rx_used: list[tuple[int, int, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        fl = self.scenario.flocking
        self.params = flocking.FlockingParams(
            d_des_m=fl.d_des_m, eps=fl.eps, alpha=fl.alpha, lambda_=fl.lambda_, k1=fl.k1,
            k2=fl.k2, bias_speed=fl.bias_speed, gamma=fl.gamma, height_m=fl.height_m,
            smoothing=fl.smoothing)
        self._control_every = max(1, round(1.0 / (fl.control_hz * self.scenario.run.frame_s)))

    # --- inputs ---------------------------------------------------------------------------
    @property
    def control_every(self) -> int:
        """Frames per control step."""
        return self._control_every

    def receive(self, t: float, payloads: tuple[bytes, ...], tx_s: tuple[float, ...] = ()
                ) -> None:
        """Pose broadcasts delivered by netem (``tx_s``: when each went on the air);
        invalid ones are dropped and counted."""
        for i, raw in enumerate(payloads):
            pose = try_decode(Pose, raw, "rx", self.drops)
            if pose is None or pose.src == self.agent_id:
                continue
            on_air = tx_s[i] if i < len(tx_s) and tx_s[i] >= 0.0 else pose.t
            self._rx_used.append((pose.src, pose.seq, on_air))
            old = self.neighbours.get(pose.src)
            if old is None or pose.t >= old.pose.t:  # never go back in time on reordering
                self.neighbours[pose.src] = Neighbour(pose, t)

    def _expire(self, t: float) -> None:
        stale = self.scenario.flocking.stale_s
        for src in [s for s, nb in self.neighbours.items() if t - nb.received_t > stale]:
            del self.neighbours[src]

    def _relative(self, odom: Odom) -> tuple[np.ndarray, np.ndarray]:
        if self.scenario.sensing.mode == "uvdar":
            if not self.detections or odom.t - self.detections_t > self.scenario.flocking.stale_s:
                return np.zeros(0), np.zeros(0)
            body = np.array([[d["x"], d["y"]] for d in self.detections], dtype=float)
            return flocking.range_bearing_body(body)
        if not self.neighbours:
            return np.zeros(0), np.zeros(0)
        xy = np.array([[nb.pose.x, nb.pose.y] for _, nb in sorted(self.neighbours.items())])
        return flocking.range_bearing_exchange((odom.x, odom.y), odom.yaw, xy)

    # --- the step ---------------------------------------------------------------------------
    def step(self, odom: Odom, rx: tuple[bytes, ...] = (), uvdar: Uvdar | None = None,
             rx_tx_s: tuple[float, ...] = ()) -> Ref:
        t = odom.t
        self.receive(t, rx, rx_tx_s)
        input_age_max_s = -1.0
        if uvdar is not None:
            self.detections, self.detections_t = uvdar.detections, t
        self._expire(t)
        self._mission(odom)
        control_due = odom.k % self._control_every == 0
        payloads: tuple[bytes, ...] = ()
        height = self.params.height_m
        if self.state == "hover":
            self.ref = (self.hold_xy[0], self.hold_xy[1], height, self.eta_hold)
        elif self.state == "stopped":
            self.ref = (self.hold_xy[0], self.hold_xy[1], height, self.eta_hold)
        elif self.state == "landing":
            self.ref = (self.hold_xy[0], self.hold_xy[1], 0.0, self.eta_hold)
        elif self.state == "swarming" and control_due:
            d, phi = self._relative(odom)
            input_age_max_s = self._input_age_max(t)
            if self.scenario.flocking.virtual_heading:
                out, self.h_v = flocking.virtual_heading_step(
                    self.params, odom.x, odom.y, odom.yaw, self.h_v, self.eta_hold, d, phi)
            else:
                out = flocking.flocking_step(self.params, odom.x, odom.y, odom.yaw, self.eta_s,
                                             d, phi)
                self.eta_s = out.eta_s
            self.last_used = int(out.used.sum())
            self.ref = (out.x_d, out.y_d, out.z_d, out.eta_d)
        airborne = self.state in ("hover", "swarming", "stopped")
        if airborne and control_due and self.scenario.sensing.mode == "exchange":
            pose = Pose(src=self.agent_id, seq=self.seq, t=t, x=odom.x, y=odom.y, z=odom.z,
                        yaw=odom.yaw)
            self.seq += 1
            payloads = (pose.encode(),)
        ages = [t - nb.received_t for nb in self.neighbours.values()]
        if self.scenario.sensing.mode == "uvdar" and self.detections_t >= 0:
            ages = [t - self.detections_t]
        used, self._rx_used = self._rx_used, []
        return Ref(k=odom.k, t=t, id=self.agent_id, x=self.ref[0], y=self.ref[1], z=self.ref[2],
                  yaw=self.ref[3], state=self.state, neighbours=self.last_used,
                  input_age_s=min(ages) if ages else -1.0, invalid=self.drops.total,
                  payloads=payloads, rx_src=tuple(u[0] for u in used),
                  rx_seq=tuple(u[1] for u in used), rx_tx_s=tuple(u[2] for u in used),
                  input_age_max_s=input_age_max_s, late_steps=self.late_steps,
                  skipped_steps=self.skipped_steps)

    def _input_age_max(self, t: float) -> float:
        """Age (s) of the oldest input this control step used; -1 when none."""
        if self.scenario.sensing.mode == "uvdar":
            return max(0.0, t - self.detections_t) if self.detections else -1.0
        if not self.neighbours:
            return -1.0
        return max(0.0, max(t - nb.pose.t for nb in self.neighbours.values()))

    def _mission(self, odom: Odom) -> None:
        """Mission state machine: idle -> hover (takeoff) -> swarming (start) -> stopped -> landing."""
        target = PHASE_OF.get(odom.mission, self.state)
        if target == self.state:
            return
        if target in ("hover", "stopped", "landing"):
            self.hold_xy = (odom.x, odom.y)
            self.eta_hold = odom.yaw
        if target == "swarming":
            self.eta_s = odom.yaw  # the smoothed heading starts at the physical one
            self.h_v = odom.yaw
            self.eta_hold = odom.yaw
            self.ref = (odom.x, odom.y, self.params.height_m, odom.yaw)
        if target == "idle":
            self.ref = (odom.x, odom.y, 0.0, odom.yaw)
        self.state = target
