"""The per-UAV stack without I/O: mission state machine, neighbour table, 5 Hz control.

``AgentStack.step(odom, rx_payloads, uvdar)`` is called once per world frame with the
inputs stamped for that frame and returns the frame's one output message: the
reference and the radio transmissions (``Ref.payloads``). It does not know whether the
run is lockstep or realtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from agent import flocking
from emulator.config import Scenario
from emulator.mission import PHASE_OF
from emulator.errors import ProtocolError
from emulator.protocol import DropCounter, Odom, Pose, Ref, Uvdar
from sensing import sensing_mode


@dataclass(slots=True)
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
    #: UVDAR: identity -> (time of the message that last saw it, its detections there);
    #: a neighbour not seen for ``flocking.stale_s`` is dropped (docs/reference.md 1.8)
    held_detections: dict[int, tuple[float, list[dict]]] = field(default_factory=dict)
    eta_s: float = 0.0
    h_v: float = 0.0
    eta_hold: float = 0.0
    hold_xy: tuple[float, float] = (0.0, 0.0)
    ref: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    seq: int = 0
    last_used: int = 0
    last_used_ids: tuple[int, ...] = ()  # who the last control step used (ref.used)
    late_steps: int = 0  # set by the node: frames stepped without an announced input
    skipped_steps: int = 0  # set by the node: control frames never stepped
    _control_every: int = 0
    _rx_used: list[tuple[int, int, float]] = field(default_factory=list)
    # whether the neighbour table is in arrival order (oldest received_t first; see
    # :meth:`receive`): the stale entries are then a prefix, the newest the last
    _arrival_order: bool = True

    def __post_init__(self) -> None:
        fl = self.scenario.flocking
        self.params = flocking.FlockingParams.from_config(fl)
        self._control_every = max(1, round(1.0 / (fl.control_hz * self.scenario.run.frame_s)))
        self.sensing = sensing_mode(self.scenario)

    # --- inputs ---------------------------------------------------------------------------
    @property
    def control_every(self) -> int:
        """Frames per control step."""
        return self._control_every

    def receive(self, t: float, payloads: tuple[bytes, ...], tx_s: tuple[float, ...] = ()
                ) -> None:
        """Pose broadcasts delivered by netem (``tx_s``: when each went on the air);
        invalid ones are dropped and counted."""
        decode, table, me, n_tx = Pose.decode, self.neighbours, self.agent_id, len(tx_s)
        used = self._rx_used.append
        first = True  # the first entry this call makes: later ones follow it at the same t
        for i, raw in enumerate(payloads):
            try:
                pose = decode(raw)
            except ProtocolError as e:
                self.drops.drop("rx", e)
                continue
            src = pose.src
            if src == me:
                continue
            on_air = tx_s[i] if i < n_tx and tx_s[i] >= 0.0 else pose.t
            used((src, pose.seq, on_air))
            old = table.get(src)
            if old is None or pose.t >= old.pose.t:  # never go back in time on reordering
                if old is not None:  # moved to the end: the table stays in arrival order
                    del table[src]
                if first:
                    first = False  # after it, the newest received_t is t: none is later
                    if table and t < self.newest_received_t():
                        self._arrival_order = False  # stepped back in time: scan from now on
                table[src] = Neighbour(pose, t)

    def newest_received_t(self) -> float:
        """The latest ``received_t`` in the (non-empty) neighbour table."""
        if self._arrival_order:
            return next(reversed(self.neighbours.values())).received_t
        return max(nb.received_t for nb in self.neighbours.values())

    def _expire(self, t: float) -> None:
        stale = self.scenario.flocking.stale_s
        table = self.neighbours
        if self._arrival_order:  # oldest first: the stale ones are a prefix
            gone = []
            for s, nb in table.items():
                if t - nb.received_t <= stale:
                    break
                gone.append(s)
        else:
            gone = [s for s, nb in table.items() if t - nb.received_t > stale]
        for src in gone:
            del table[src]

    # --- the step ---------------------------------------------------------------------------
    def step(self, odom: Odom, rx: tuple[bytes, ...] = (), uvdar: Uvdar | None = None,
             rx_tx_s: tuple[float, ...] = ()) -> Ref:
        t = odom.t
        self.receive(t, rx, rx_tx_s)
        input_age_max_s = -1.0
        if uvdar is not None:
            self.detections, self.detections_t = uvdar.detections, t
            self.sensing.detected(self, t)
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
            d, phi = self.sensing.relative(self, odom)
            input_age_max_s = self.sensing.input_age_max(self, t)
            if self.scenario.flocking.virtual_heading:
                out, self.h_v = flocking.virtual_heading_step(
                    self.params, odom.x, odom.y, odom.yaw, self.h_v, self.eta_s,
                    self.eta_hold, d, phi)
                self.eta_s = out.eta_s
            else:
                out = flocking.flocking_step(self.params, odom.x, odom.y, odom.yaw, self.eta_s,
                                             d, phi)
                self.eta_s = out.eta_s
            self.last_used = int(out.used.sum())
            ids = self.sensing.neighbour_ids(self, odom)
            self.last_used_ids = (tuple(i for i, u in zip(ids, out.used.tolist()) if u)
                                  if len(ids) == len(out.used) else ())
            self.ref = (out.x_d, out.y_d, out.z_d, out.eta_d)
        airborne = self.state in ("hover", "swarming", "stopped")
        if airborne and control_due and self.sensing.uses_radio:
            pose = Pose(src=self.agent_id, seq=self.seq, t=t, x=odom.x, y=odom.y, z=odom.z,
                        yaw=odom.yaw)
            self.seq += 1
            payloads = (pose.encode(),)
        input_age_s = self.sensing.input_age_min(self, t)
        used, self._rx_used = self._rx_used, []
        return Ref(k=odom.k, t=t, id=self.agent_id, x=self.ref[0], y=self.ref[1], z=self.ref[2],
                  yaw=self.ref[3], state=self.state, neighbours=self.last_used,
                  used=self.last_used_ids,
                  input_age_s=input_age_s, invalid=self.drops.total,
                  payloads=payloads, rx_src=tuple(u[0] for u in used),
                  rx_seq=tuple(u[1] for u in used), rx_tx_s=tuple(u[2] for u in used),
                  input_age_max_s=input_age_max_s, late_steps=self.late_steps,
                  skipped_steps=self.skipped_steps)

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
