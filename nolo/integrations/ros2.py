"""A ROS 2 node that drives a robot with any nolo navigator: a thin rclpy shell over a pure-Python core.

    ros2 run ... / python -m nolo.integrations.ros2 --ros-args \\
        -p policy:=model.nolo -p context_video:=walk_bag -p goal_image:=mug.png \\
        -p image_topic:=/camera/image_raw -p step_length:=0.25 -p turn_angle_deg:=30.0

Subscribes: ``image_topic`` (sensor_msgs/Image, or CompressedImage with ``compressed:=true``),
``~/goal_image`` (sensor_msgs/Image: a new goal at run time).
Publishes: ``~/action`` (std_msgs/String: MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, STOP),
``cmd_vel`` (geometry_msgs/Twist: one primitive as a velocity held for ``action_duration`` seconds,
then zero), ``~/goal_reached`` (std_msgs/Bool: True on STOP, False when ``max_steps`` ran out).
Service: ``~/reset`` (std_srvs/Trigger): read the ``context_video`` / ``goal_image`` parameters
again and restart the episode. ``policy`` is a run folder or bundle (in-process NoloPolicy), or
``server_url`` a `nolo serve` address (PolicyClient); ``context_video`` any recording
`nolo.data.recordings.read_frames` reads (video file, rosbag2, LeRobotDataset v3).

Everything but the shell (`main`) is plain Python and is tested without ROS: message conversion
(nolo/integrations/ros_messages.py), the action-to-Twist rule and the state machine
(`NavigatorCore`), with message classes from rclpy or from the `rosbags` typestore alike.
``rclpy`` is imported only inside `main`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nolo.actions import ACTION_NAMES, Action
from nolo.integrations.ros_messages import to_rgb

TWIST, VECTOR3, STRING, BOOL = "geometry_msgs/msg/Twist", "geometry_msgs/msg/Vector3", "std_msgs/msg/String", "std_msgs/msg/Bool"

IDLE, READY, REACHED, GAVE_UP, ERROR = "idle", "ready", "reached", "gave_up", "error"


@dataclass
class MotionConfig:
    """How a primitive action becomes a velocity command."""

    step_length: float = 0.25  # metres of one MOVE_FORWARD (the simulator's)
    turn_angle_deg: float = 30.0  # degrees of one TURN_LEFT / TURN_RIGHT
    action_duration: float = 1.0  # seconds each command is held
    settle: float = 0.2  # seconds after a command before the next frame is used

    def validate(self) -> None:
        if not (self.step_length > 0 and self.turn_angle_deg > 0 and self.action_duration > 0 and self.settle >= 0):
            raise ValueError("step_length, turn_angle_deg and action_duration must be > 0, settle >= 0")


def action_velocity(action: int, motion: MotionConfig) -> tuple[float, float]:
    """(linear.x m/s, angular.z rad/s) that execute ``action`` in ``motion.action_duration`` seconds
    (REP 103: x forward, z up, so a left turn is positive)."""
    d = motion.action_duration
    if action == Action.MOVE_FORWARD:
        return motion.step_length / d, 0.0
    if action == Action.TURN_LEFT:
        return 0.0, math.radians(motion.turn_angle_deg) / d
    if action == Action.TURN_RIGHT:
        return 0.0, -math.radians(motion.turn_angle_deg) / d
    if action == Action.STOP:
        return 0.0, 0.0
    raise ValueError(f"unknown action code {action!r}")


class Messages:
    """Builds the published messages from a table of message classes by ROS type name: rclpy's
    (`Messages.from_rclpy()`) or a `rosbags` typestore's (`Messages(store.types)`)."""

    def __init__(self, types: Mapping[str, Any]):
        self.types = types

    @classmethod
    def from_rclpy(cls) -> Messages:
        from geometry_msgs.msg import Twist, Vector3
        from std_msgs.msg import Bool, String

        return cls({TWIST: Twist, VECTOR3: Vector3, STRING: String, BOOL: Bool})

    def twist(self, linear_x: float, angular_z: float):
        v = self.types[VECTOR3]
        return self.types[TWIST](linear=v(x=float(linear_x), y=0.0, z=0.0), angular=v(x=0.0, y=0.0, z=float(angular_z)))

    def string(self, text: str):
        return self.types[STRING](data=str(text))

    def bool(self, value: bool):
        return self.types[BOOL](data=bool(value))


@dataclass
class Decision:
    """What the node publishes for one frame."""

    action: int
    name: str
    twist: Any  # geometry_msgs/Twist for the action
    duration: float  # seconds to hold it before a zero Twist
    action_msg: Any  # std_msgs/String
    reached: Any | None = None  # std_msgs/Bool when the episode ended
    step: int = 0


@dataclass
class NavigatorCore:
    """The node's logic: episode state, frame pacing, policy calls, the messages to publish.

    ``policy`` has reset(context, goal) / act(frame) (NoloPolicy, PolicyClient, any navigator).
    Frames arriving while a command runs (``action_duration + settle`` after the last decision)
    are dropped: the policy sees one frame per primitive action, as in training.
    """

    policy: Any
    messages: Messages
    motion: MotionConfig = field(default_factory=MotionConfig)
    max_steps: int = 500
    clock: Callable[[], float] = time.monotonic
    state: str = IDLE
    context: Any = None
    goal: np.ndarray | None = None
    steps: int = 0
    error: str | None = None
    _busy_until: float = -math.inf

    def __post_init__(self):
        self.motion.validate()

    # ------------------------------------------------------------------ episode
    def set_context(self, context) -> None:
        """A context video: a path any recording reader takes, or (N, H, W, 3) frames."""
        if isinstance(context, (str, bytes)) or hasattr(context, "__fspath__"):
            from nolo.data.recordings import read_frames

            context = read_frames(context)
        self.context = np.asarray(context)
        self._restart()

    def set_goal(self, goal) -> None:
        """A goal image: a path, an RGB array, or a sensor_msgs Image / CompressedImage."""
        if hasattr(goal, "data") and (hasattr(goal, "encoding") or hasattr(goal, "format")):
            goal = to_rgb(goal)
        elif isinstance(goal, str) or hasattr(goal, "__fspath__"):
            from nolo.serving.policy import load_image

            goal = load_image(goal)
        self.goal = np.asarray(goal)
        self._restart()

    def _restart(self) -> None:
        self.steps, self._busy_until, self.error = 0, -math.inf, None
        if self.context is None or self.goal is None:
            self.state = IDLE
            return
        try:
            self.policy.reset(self.context, self.goal)
        except Exception as exc:  # noqa: BLE001 - reported on the node's log, the node lives on
            self.state, self.error = ERROR, f"reset failed: {type(exc).__name__}: {exc}"
            return
        self.state = READY

    # ------------------------------------------------------------------ frames
    def on_image(self, msg) -> Decision | None:
        """One camera message in; a Decision to publish, or None (not ready, busy, or done)."""
        if self.state != READY:
            return None
        now = self.clock()
        if now < self._busy_until:
            return None
        frame = to_rgb(msg) if not isinstance(msg, np.ndarray) else msg
        try:
            action = int(self.policy.act(frame))
        except Exception as exc:  # noqa: BLE001
            self.state, self.error = ERROR, f"act failed: {type(exc).__name__}: {exc}"
            return None
        self.steps += 1
        reached = None
        if action == Action.STOP:
            self.state = REACHED
            reached = self.messages.bool(True)
        elif self.steps >= self.max_steps:
            self.state = GAVE_UP
            reached = self.messages.bool(False)
        lin, ang = action_velocity(action, self.motion)
        duration = 0.0 if action == Action.STOP else self.motion.action_duration
        self._busy_until = now + duration + self.motion.settle
        return Decision(action, ACTION_NAMES[action], self.messages.twist(lin, ang), duration,
                        self.messages.string(ACTION_NAMES[action]), reached, self.steps)

    def halt(self):
        """The zero Twist that ends a command."""
        return self.messages.twist(0.0, 0.0)


def make_policy_from_params(policy: str = "", server_url: str = "", token: str = "", device: str = "cpu"):
    """The navigator the node drives: a PolicyClient when ``server_url`` is set, else a NoloPolicy
    (run folder or bundle) or any `nolo eval` method spec."""
    if server_url:
        from nolo.client import PolicyClient

        return PolicyClient(server_url, token=token or None)
    if not policy:
        raise ValueError("set the parameter policy (run folder, bundle or method spec) or server_url")
    from nolo.serving.server import policy_factory

    factory, _ = policy_factory(policy, **({"device": device} if device and device != "cpu" else {}))
    return factory()


def main(argv: list[str] | None = None) -> None:  # pragma: no cover - needs a ROS 2 installation
    """The rclpy shell: parameters, subscriptions, publishers, the reset service."""
    try:
        import rclpy
        from rclpy.node import Node
        from sensor_msgs.msg import CompressedImage, Image
        from std_msgs.msg import Bool, String
        from std_srvs.srv import Trigger
    except ImportError as exc:
        raise SystemExit(f"the ROS 2 node needs a sourced ROS 2 installation (rclpy): {exc}") from None
    from geometry_msgs.msg import Twist

    class NoloNode(Node):
        def __init__(self):
            super().__init__("nolo_navigator")
            p = {name: self.declare_parameter(name, default).value for name, default in (
                ("policy", ""), ("server_url", ""), ("token", ""), ("device", "cpu"), ("context_video", ""),
                ("goal_image", ""), ("image_topic", "/camera/image_raw"), ("compressed", False),
                ("cmd_vel_topic", "cmd_vel"), ("step_length", 0.25), ("turn_angle_deg", 30.0),
                ("action_duration", 1.0), ("settle", 0.2), ("max_steps", 500))}
            motion = MotionConfig(p["step_length"], p["turn_angle_deg"], p["action_duration"], p["settle"])
            policy = make_policy_from_params(p["policy"], p["server_url"], p["token"], p["device"])
            self.core = NavigatorCore(policy, Messages.from_rclpy(), motion, int(p["max_steps"]),
                                      clock=lambda: self.get_clock().now().nanoseconds * 1e-9)
            self.pub_action = self.create_publisher(String, "~/action", 10)
            self.pub_twist = self.create_publisher(Twist, p["cmd_vel_topic"], 10)
            self.pub_reached = self.create_publisher(Bool, "~/goal_reached", 10)
            self.create_subscription(CompressedImage if p["compressed"] else Image, p["image_topic"], self.on_image, 1)
            self.create_subscription(Image, "~/goal_image", self.on_goal, 1)
            self.create_service(Trigger, "~/reset", self.on_reset)
            self._halt_timer = None
            self.load_from_parameters()

        def load_from_parameters(self) -> str:
            ctx = self.get_parameter("context_video").value
            goal = self.get_parameter("goal_image").value
            if ctx:
                self.core.set_context(ctx)
            if goal:
                self.core.set_goal(goal)
            msg = f"state {self.core.state}" + (f": {self.core.error}" if self.core.error else "")
            self.get_logger().info(msg)
            return msg

        def on_reset(self, request, response):
            try:
                response.message = self.load_from_parameters()
                response.success = self.core.state == READY
            except ValueError as exc:
                response.success, response.message = False, str(exc)
            return response

        def on_goal(self, msg):
            self.core.set_goal(msg)

        def on_image(self, msg):
            decision = self.core.on_image(msg)
            if self.core.error:
                self.get_logger().error(self.core.error)
            if decision is None:
                return
            self.pub_action.publish(decision.action_msg)
            self.pub_twist.publish(decision.twist)
            if decision.reached is not None:
                self.pub_reached.publish(decision.reached)
            if self._halt_timer is not None:
                self._halt_timer.cancel()
            if decision.duration > 0:
                def halt():
                    self.pub_twist.publish(self.core.halt())
                    self._halt_timer.cancel()

                self._halt_timer = self.create_timer(decision.duration, halt)

    rclpy.init(args=argv)
    node = NoloNode()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.pub_twist.publish(node.core.halt())
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":  # pragma: no cover
    main()
