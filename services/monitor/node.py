"""The monitor node: the Executive wired to the bus.

Inputs are latest-value subscriptions (joint state, obstacle set) whose worker threads only
wake the loop; the loop thread owns the executive, takes ExecuteRequests and operator Commands
from an Inbox, steps the executive on every new input (and at least every ``tick_s`` so stale
perception is noticed without new messages — a timed wait, never a busy loop), carries out
its actions (bridge commands, planner queries) and publishes MonitorStatus on every check.

Keys: serves ``P/monitor/execute`` (ExecuteRequest → Ack) and ``P/monitor/command``
(Command stop|resume → Ack, an extension of the contract, see SCHEMAS.md); publishes
``P/monitor/status``.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import schemas
from schemas import keys
from services.bridge.controller import BridgeConfig
from services.bridge.follower import FollowerConfig
from services.common.bus import Bus, BusError, ack_error
from services.common.config import from_dict
from services.common.inbox import Inbox
from services.common.link_geometry import RobotCollisionModel
from services.common.robot_model import RobotConfig, load_robot
from services.common.service import service_main

from .executive import BridgeCommand, Executive, Inputs, MonitorConfig, PlanQuery

log = logging.getLogger(__name__)


def monitor_command_key(prefix: str) -> str:
    return f"{prefix}/monitor/command"


class MonitorNode:
    """Owns the executive and its loop thread."""

    def __init__(self, bus: Bus, config: MonitorConfig, robot: RobotConfig, link_padding_m: float,
                 bridge: BridgeConfig = BridgeConfig(), command_timeout_s: float = 0.5, plan_timeout_s: float = 2.0,
                 tick_s: float = 0.02):
        self.bus = bus
        model = load_robot(robot)
        # The bridge's stop limits (same config section) predict where a stopping arm will be.
        follower = bridge.follower_config(FollowerConfig().control_period_s)
        self.executive = Executive(config, model, RobotCollisionModel(model, padding_m=link_padding_m), follower)
        self.command_timeout_s = command_timeout_s
        self.plan_timeout_s = plan_timeout_s
        self.tick_s = tick_s
        self.wake = threading.Event()
        self.inbox: Inbox = Inbox("monitor loop", self.wake)
        p = bus.prefix
        self._states = bus.subscribe_latest(keys.robot_state(p), schemas.JointState, on_message=self._on_state)
        # The newest state and when it came (wall clock), set in one assignment by the
        # subscriber so the loop always reads a matching pair.
        self._state_arrival: tuple[schemas.JointState | None, int | None] = (None, None)
        self.obstacles = bus.subscribe_latest(keys.scene_obstacles(p), schemas.ObstacleSet, on_message=self._poke)
        self.alive = bus.watch_alive()
        self.status = bus.publisher(keys.monitor_status(p))
        bus.queryable(keys.monitor_execute(p), lambda r: self.inbox.submit(r, 2.0), schemas.ExecuteRequest, ack_error)
        bus.queryable(monitor_command_key(p), lambda c: self.inbox.submit(c, 2.0), schemas.Command, ack_error)
        self._last_obstacle_seq = None
        self._last_published_state = ""
        self._last_published_ns = 0
        # Plans are asked for in a worker so the loop keeps checking inputs meanwhile (a long
        # plan must not make the monitor's own perception input look stale).
        self._planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan")
        self._plan_answers: queue.Queue = queue.Queue()

    def _poke(self, _msg) -> None:
        self.wake.set()

    def _on_state(self, state: schemas.JointState) -> None:
        self._state_arrival = (state, time.time_ns())
        self.wake.set()

    def run(self, stop: threading.Event) -> None:
        try:
            while not stop.is_set():
                self.wake.wait(self.tick_s)
                self.wake.clear()
                self.iterate()
        finally:
            self._planner.shutdown(wait=True, cancel_futures=True)
            self.inbox.close("the monitor is shutting down")
            if self.executive.run is not None:
                self._send(BridgeCommand(schemas.Command(action="stop", reason="monitor shutting down")))

    def iterate(self) -> None:
        ex = self.executive
        js, _ = self._state_arrival
        for pending in self.inbox.take():
            request = pending.request
            if isinstance(request, schemas.ExecuteRequest):
                ack, actions = ex.start(request, js, time.time_ns())
            else:
                ack, actions = ex.command(request)
            pending.answer(ack)
            self._carry_out(actions)
        while not self._plan_answers.empty():
            response = self._plan_answers.get_nowait()
            self._carry_out(ex.on_plan(response, self.obstacles.latest(), self._state_arrival[0], time.time_ns()))
        # Read the inputs after the blocking work above, so their ages are measured fairly.
        js, state_received_ns = self._state_arrival
        obstacles = self.obstacles.latest()
        new = obstacles is not None and obstacles.seq != self._last_obstacle_seq
        if new:
            self._last_obstacle_seq = obstacles.seq
        inputs = Inputs(now_ns=time.time_ns(), joint_state=js, obstacles=obstacles, new_obstacles=new,
                        alive=self.alive.alive_services(), state_received_ns=state_received_ns)
        actions, status = ex.step(inputs)
        self._carry_out(actions)
        now = time.time_ns()
        if new or status.state != self._last_published_state or now - self._last_published_ns > 100_000_000:
            self.status.put(status)
            self._last_published_state = status.state
            self._last_published_ns = now

    def _carry_out(self, actions: list) -> None:
        # Plan queries first: handing one to the worker takes microseconds, and the plan then
        # runs while the bridge command (a stop, most urgently) waits for its ack.
        for action in actions:
            if isinstance(action, PlanQuery):
                self._planner.submit(self._ask_planner, action.request)
        for action in actions:
            if isinstance(action, BridgeCommand):
                self._send(action)

    def _ask_planner(self, request: schemas.PlanRequest) -> None:
        t0 = time.perf_counter()
        try:
            response = self.bus.query(keys.planner_plan(self.bus.prefix), request, schemas.PlanResponse, self.plan_timeout_s)
            log.info("plan answered in %.1f ms (%.1f ms of planning): %s", (time.perf_counter() - t0) * 1e3,
                     response.compute_ms, response.status)
        except BusError as e:
            log.warning("planner: %s", e)
            response = None
        self._plan_answers.put(response)
        self.wake.set()

    def _send(self, action: BridgeCommand) -> None:
        try:
            ack = self.bus.query(keys.robot_command(self.bus.prefix), action.command, schemas.Ack, self.command_timeout_s)
        except BusError as e:
            log.error("robot bridge: %s", e)
            ack = None
        if ack is not None and not ack.ok:
            log.warning("bridge refused %s: %s", action.command.action, ack.error)
        self.executive.on_command_ack(action.command, ack, time.time_ns())


def run(bus: Bus, args, stop: threading.Event) -> None:
    settings = args.settings
    config = from_dict(MonitorConfig, settings.get("monitor", {}), f"{args.config or 'config'}: monitor")
    robot = from_dict(RobotConfig, settings.get("robot", {}), f"{args.config or 'config'}: robot")
    bridge = from_dict(BridgeConfig, settings.get("bridge", {}), f"{args.config or 'config'}: bridge")
    node = MonitorNode(bus, config, robot, link_padding_m=float(settings.get("link_padding_m", 0.0)), bridge=bridge)
    node.run(stop)


def main(argv: list[str] | None = None) -> int:
    return service_main("monitor", run, argv, prog="python -m services.monitor",
                        description="collision monitor and executive")


if __name__ == "__main__":
    sys.exit(main())
