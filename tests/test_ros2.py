"""The ROS 2 node's pure-Python core with the real ROS 2 message definitions (rosbags typestore):
Image conversion, action-to-Twist, pacing, STOP / goal reached, errors; rclpy never imported."""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from nolo.actions import Action
from nolo.integrations.ros2 import (
    ERROR,
    GAVE_UP,
    IDLE,
    REACHED,
    READY,
    Messages,
    MotionConfig,
    NavigatorCore,
    action_velocity,
)
from nolo.integrations.ros_messages import (
    MessageError,
    image_to_rgb,
    make_compressed,
    make_image,
    to_rgb,
    typestore,
)

STORE = typestore()
IMAGE = "sensor_msgs/msg/Image"


def picture(h=24, w=40):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 6, yy * 10, (xx + yy) * 3], -1).astype(np.uint8)


def wire(msg, msgtype=IMAGE):
    """Through CDR and back, as a message arrives from the wire."""
    return STORE.deserialize_cdr(STORE.serialize_cdr(msg, msgtype), msgtype)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_image_messages_convert(encoding):
    rgb = picture()
    got = image_to_rgb(wire(make_image(STORE, rgb, encoding)))
    want = np.repeat(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, -1) if encoding == "mono8" else rgb
    assert got.dtype == np.uint8 and np.array_equal(got, want)


def test_image_messages_with_padding_16bit_and_compressed():
    t = STORE.types
    rgb = picture()
    h, w = rgb.shape[:2]
    padded = np.zeros((h, w * 3 + 8), np.uint8)
    padded[:, : w * 3] = rgb.reshape(h, -1)
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="cam")
    msg = t[IMAGE](header=header, height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3 + 8, data=padded.reshape(-1))
    assert np.array_equal(image_to_rgb(wire(msg)), rgb)
    mono16 = (rgb[..., 0].astype(np.uint16) << 8) | 7
    for big in (0, 1):
        data = mono16.astype(">u2" if big else "<u2").tobytes()
        m = t[IMAGE](header=header, height=h, width=w, encoding="mono16", is_bigendian=big, step=w * 2,
                     data=np.frombuffer(data, np.uint8).copy())
        assert np.array_equal(image_to_rgb(wire(m))[..., 0], rgb[..., 0])
    comp = wire(make_compressed(STORE, rgb, "png"), "sensor_msgs/msg/CompressedImage")
    assert np.array_equal(to_rgb(comp), rgb)
    bad = t[IMAGE](header=header, height=h, width=w, encoding="32FC1", is_bigendian=0, step=w * 4, data=np.zeros(h * w * 4, np.uint8))
    with pytest.raises(MessageError, match="32FC1"):
        to_rgb(bad)
    short = t[IMAGE](header=header, height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3, data=np.zeros(10, np.uint8))
    with pytest.raises(MessageError, match="needs"):
        to_rgb(short)


def test_actions_become_twists():
    m = MotionConfig(step_length=0.5, turn_angle_deg=45.0, action_duration=2.0)
    assert action_velocity(Action.MOVE_FORWARD, m) == (0.25, 0.0)
    assert action_velocity(Action.TURN_LEFT, m) == (0.0, pytest.approx(math.radians(45) / 2))
    assert action_velocity(Action.TURN_RIGHT, m) == (0.0, pytest.approx(-math.radians(45) / 2))
    assert action_velocity(Action.STOP, m) == (0.0, 0.0)
    twist = Messages(STORE.types).twist(*action_velocity(Action.TURN_LEFT, m))
    back = wire(twist, "geometry_msgs/msg/Twist")
    assert back.linear.x == 0.0 and back.angular.z == pytest.approx(math.radians(22.5))
    with pytest.raises(ValueError):
        MotionConfig(step_length=0).validate()


class Scripted:
    def __init__(self, actions, fail_at=None):
        self.actions, self.fail_at, self.resets, self.seen = list(actions), fail_at, 0, []

    def reset(self, context, goal):
        self.resets += 1
        self.i = 0

    def act(self, frame):
        self.seen.append(frame.shape)
        if self.fail_at is not None and self.i == self.fail_at:
            raise RuntimeError("boom")
        a = self.actions[self.i]
        self.i += 1
        return a


class Clock:
    t = 0.0

    def __call__(self):
        return self.t


def test_state_machine_paces_frames_and_reports_the_goal():
    clock = Clock()
    policy = Scripted([0, 1, 2, 3])
    core = NavigatorCore(policy, Messages(STORE.types), MotionConfig(action_duration=1.0, settle=0.5), clock=clock)
    frame = wire(make_image(STORE, picture(), "bgr8"))
    assert core.on_image(frame) is None and core.state == IDLE  # no context, no goal yet
    core.set_context(np.zeros((5, 24, 40, 3), np.uint8))
    assert core.state == IDLE
    core.set_goal(wire(make_image(STORE, picture(), "rgb8")))  # a goal from an Image topic
    assert core.state == READY and policy.resets == 1
    d = core.on_image(frame)
    assert d.name == "MOVE_FORWARD" and d.action_msg.data == "MOVE_FORWARD" and d.twist.linear.x == 0.25 and d.duration == 1.0
    clock.t = 1.4
    assert core.on_image(frame) is None  # the command and its settle time are still running
    names = []
    for t in (1.5, 3.0, 4.5):
        clock.t = t
        d = core.on_image(frame)
        names.append(d.name)
    assert names == ["TURN_LEFT", "TURN_RIGHT", "STOP"]
    assert d.reached.data is True and d.twist.linear.x == 0.0 and d.twist.angular.z == 0.0 and core.state == REACHED
    clock.t = 10
    assert core.on_image(frame) is None and policy.seen == [(24, 40, 3)] * 4
    core.set_goal(picture())  # a new goal starts a new episode
    assert core.state == READY and core.steps == 0 and policy.resets == 2


def test_max_steps_and_policy_errors():
    clock = Clock()
    core = NavigatorCore(Scripted([0] * 10), Messages(STORE.types), MotionConfig(action_duration=0.1, settle=0.0),
                         max_steps=3, clock=clock)
    core.set_context(np.zeros((5, 8, 8, 3), np.uint8))
    core.set_goal(np.zeros((8, 8, 3), np.uint8))
    out = []
    for i in range(5):
        clock.t = i
        out.append(core.on_image(np.zeros((8, 8, 3), np.uint8)))
    assert [d is not None for d in out] == [True, True, True, False, False]
    assert out[2].reached.data is False and core.state == GAVE_UP
    broken = NavigatorCore(Scripted([0], fail_at=0), Messages(STORE.types), clock=clock)
    broken.set_context(np.zeros((5, 8, 8, 3), np.uint8))
    broken.set_goal(np.zeros((8, 8, 3), np.uint8))
    assert broken.on_image(np.zeros((8, 8, 3), np.uint8)) is None and broken.state == ERROR and "boom" in broken.error


def test_core_drives_a_trained_policy_from_a_bag(tmp_path):
    from nolo.data.dataset import Dataset
    from nolo.data.rosbag import write_rosbag
    from nolo.serving.policy import NoloPolicy
    from tests.helpers.tiny_runs import make_tiny_run

    class Factory:  # tmp_path_factory's mktemp, under this test's folder
        def mktemp(self, name):
            p = tmp_path / name
            p.mkdir()
            return p

    root, run_dir = make_tiny_run(Factory(), "train.labels=ground_truth")
    frames = Dataset(root).scenes()[0].frames()
    bag = write_rosbag(tmp_path / "walk", frames, storage="sqlite3")
    clock = Clock()
    core = NavigatorCore(NoloPolicy(run_dir), Messages(STORE.types), MotionConfig(settle=0.0), clock=clock)
    core.set_context(bag)
    core.set_goal(frames[-1])
    local = NoloPolicy(run_dir)
    local.reset(frames, frames[-1])
    for t, f in enumerate(frames[:10]):
        clock.t = 2.0 * t
        d = core.on_image(wire(make_image(STORE, f, "bgr8")))
        assert d.action == local.act(f)


def test_rclpy_is_imported_only_by_the_shell():
    code = ("import sys, nolo.integrations.ros2 as r; assert 'rclpy' not in sys.modules\n"
            "try:\n    r.main([])\nexcept SystemExit as e:\n    print(e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "needs a sourced ROS 2 installation" in out.stdout
