"""policy_node: drive with a trained checkpoint.

Usage: policy_node --ros-args -p checkpoint:=runs/mine/policy.pt [-p sample:=true ...]

Acting
    Pixel policies act on every new ``camera/image_raw`` (frames stacked as in training), state policies
    on every new ``odom`` (the state rebuilt with the latched ``track/description`` as training does).
    Each action goes out as ``cmd_action`` (UInt8), then ``cmd_vel`` (Twist; sim/actions.py). One
    command per lock-step observation, none for the observation after an episode's last step, none
    twice for a stamp (:class:`ObservationGate`); the frame stack and set-point restart each episode.

Cameras
    ``sensor_msgs/Image`` (mono8, rgb8, bgr8, rgba8, bgra8; any size) on ``camera/image_raw``, or with
    ``image_transport:=compressed`` JPEG/PNG on ``camera/image_raw/compressed`` (remap to a real camera).
    Each frame becomes the policy's by the bag reader's rule (nac_ros/bags/images.py): made square by
    ``image_fit``, area-resized, grey, so training and acting see the same pixels.

Untrusted input
    Step records and the track description are parsed with limits (nac_ros/bags/schema.py) and the
    description must pass sim/track.py's bounds; odometry must be physical (schema.odometry_pose) and on
    the track's ground; frames above 4K are refused. What is dropped gets a rate-limited warning; the
    node acts on the next well-formed observation.

Fine-tuning (``learn:=true``)
    Learns from what it does (nac_ros/learning/online.py) starting from the ``checkpoint.pt`` beside
    ``checkpoint`` (or resuming ``learn_dir``): acts by the method's exploration policy, stores each
    step in the run's replay, updates in a thread of its own, and writes nac-train checkpoints every
    ``checkpoint_interval`` steps, when the budget is spent and on Ctrl-C (``nac-train --resume``
    continues them). ``nac-loop drive --learn --record BAG`` keeps the experience as a bag.

Parameters
    checkpoint (string, required)   a nac-train ``policy.pt``, or a nac-export ``policy.onnx`` (onnxruntime)
    sample (bool, false)            false: greedy argmax Q; true: sample π_Q = softmax(Q/α)
    seed (int, 0)
    wait_for_subscribers (int, 1)   commands start once ``cmd_vel`` has this many subscribers
    torch_threads (int, 1)          0 = torch's default; also onnxruntime's intra-op threads
    image_fit (string)              center_crop | stretch | pad; default: the rule the policy trained with
    image_transport (string, raw)   raw | compressed
    publish_input (bool, false)     also publish the frame the network gets on ``policy/input_image``
    drive (bool, true)              false: advise only, for a coach (``nac-loop coach``): each action goes
                                    out on ``policy/action`` (JSON: the observation's stamp, the action,
                                    π_Q of it, the best-minus-second Q gap) instead of cmd_action/cmd_vel,
                                    and the set-point is the one the sim applied (someone else may drive)
    learn (bool, false), learn_dir (string, ``<run>/ros_finetune``), learn_steps (int, 0: the run's
    budget; N: N steps more), max_update_lag (int, 2: acting waits when updates fall further behind)
"""
from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import torch
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String, UInt8

from nac_ros.bags import schema, topics
from nac_ros.bags.images import DEFAULT_IMAGE_FIT, MAX_IMAGE_PIXELS, ImageFormatError, check_fit, convert_message
from nac_ros.bags.schema import (
    MAX_DESCRIPTION_BYTES,
    RecordError,
    odometry_pose,
    parse_json,
    parse_step_record,
    stamp_ns,
)
from nac_ros.learning.checkpoint import CheckpointError
from nac_ros.learning.policy import Policy
from nac_ros.nodes.common import NodeConfigError, RCLError, info_log, run_node
from nac_ros.nodes.qos import profile
from sim import actions
from sim.observation import state_observation
from sim.track import Track

IMAGE_TRANSPORTS = ("raw", "compressed")
# Parameters with their defaults (the module docstring says what each means); image_fit "": the policy's own rule.
PARAMETERS = {
    "checkpoint": "", "sample": False, "seed": 0, "wait_for_subscribers": 1, "torch_threads": 1, "image_fit": "",
    "image_transport": "raw", "publish_input": False, "drive": True, "learn": False, "learn_dir": "",
    "learn_steps": 0, "max_update_lag": 2,
}  # fmt: skip
ADVICE_REPEAT_S = 0.5  # drive:=false: the latest advice again this often (a coach's timeout is 1 s)
INPUT_IMAGE_TOPIC = "policy/input_image"  # publish_input:=true; reliable, so any subscriber matches it


def track_from_message(text: str) -> Track:
    """The track of a ``track/description`` message; ValueError (one line) for anything unusable."""
    return Track.from_description(parse_json(text, "track/description", MAX_DESCRIPTION_BYTES))


def odometry_on_track(msg: Odometry, track: Track) -> tuple[float, float, float, float]:
    """``(x, y, yaw, speed)`` of an Odometry a state policy may act on: within physical bounds and on the
    track's ground (the car cannot leave the walls); RecordError saying what is wrong otherwise."""
    q, pos, twist = msg.pose.pose.orientation, msg.pose.pose.position, msg.twist.twist
    x, y, yaw, speed = odometry_pose(pos.x, pos.y, q.x, q.y, q.z, q.w, twist.linear.x, twist.angular.z)
    x0, y0, x1, y1 = track.ground_extent()
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        raise RecordError(f"odometry position ({x:.6g}, {y:.6g}) is off the track's ground "
                          f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] m")
    return x, y, yaw, speed


def frame_from_message(msg: Image | CompressedImage, size: int, fit: str):
    """The policy's ``size``² mono8 frame of a camera message; ImageFormatError (one line) otherwise."""
    if isinstance(msg, Image) and msg.width * msg.height > MAX_IMAGE_PIXELS:  # before touching the data
        raise ImageFormatError(f"image is {msg.width}x{msg.height}: more than {MAX_IMAGE_PIXELS} pixels")
    return convert_message(msg, size=size, target="mono8", fit=fit)


class ObservationGate:
    """Decides which observations to act on, so each lock-step observation gets exactly one command.

    Until the first ``episode/step`` record arrives (a sim that publishes none, or a node that joined
    mid-run) every new stamp is acted on. Afterwards an observation waits until a record says what it
    is: the observation after a non-final step → act; after a final step → skip (the sim has already
    reset; a command would step the next episode); the first observation newer than a final one
    starts an episode → act. Images and records travel on different topics with no ordering between
    them, hence the wait; one that no record explains within ``timeout_ns`` is acted on anyway.
    Repeated stamps (the lock-step sim re-sends while idle) are never acted on twice.

    Stamps are untrusted: one more than ``RESTART_NS`` older than the newest starts a new stream (a
    restarted sim or camera: the gate forgets everything, the caller restarts the episode), a slightly
    older one is stale and dropped, and one more than ``MAX_AHEAD_NS`` ahead of the newest is refused
    (a stamp of 2³¹ s would otherwise silence every later frame). At most ``MAX_PENDING`` observations
    wait; the oldest give way to newer ones.
    """

    RESTART_NS = 1_000_000_000
    MAX_AHEAD_NS = 3600 * 1_000_000_000
    MAX_PENDING = 16

    def __init__(self, timeout_ns: int = 500_000_000):
        self.timeout_ns = timeout_ns
        self._forget()

    def _forget(self) -> None:
        self.records_seen = False
        self.final: dict[int, bool] = {}  # next-observation stamp -> the step before it ended the episode
        self.after_final: int | None = None  # stamp of the latest final observation
        self.pending: deque[tuple[int, object, int]] = deque()  # (stamp, observation, arrival ns)
        self.last_stamp = -1

    def record(self, next_obs_stamp: int, ended: bool) -> None:
        self.records_seen = True
        self.final[next_obs_stamp] = ended
        if ended:
            self.after_final = next_obs_stamp
        while len(self.final) > 256:  # old stamps are never asked about again
            self.final.pop(next(iter(self.final)))

    def offer(self, stamp: int, observation, now_ns: int) -> str:
        """Queue an observation; says what became of it: "queued", "repeat", "stale", "ahead" (refused)
        or "restart" (queued as the first of a new stream)."""
        newest = max([self.last_stamp, *(s for s, _, _ in self.pending)])
        status = "queued"
        if newest >= 0 and stamp > newest + self.MAX_AHEAD_NS:
            return "ahead"
        if newest >= 0 and stamp < newest - self.RESTART_NS:
            self._forget()
            status = "restart"
        elif stamp <= self.last_stamp:
            return "stale" if stamp < self.last_stamp else "repeat"
        elif any(stamp == s for s, _, _ in self.pending):
            return "repeat"
        self.pending.append((stamp, observation, now_ns))
        while len(self.pending) > self.MAX_PENDING:
            self.pending.popleft()
        return status

    def keep_newest(self) -> None:
        """Only the newest waiting observation stays (while no one listens for commands)."""
        while len(self.pending) > 1:
            self.pending.popleft()

    def ready(self, now_ns: int) -> list[tuple[int, object, bool]]:
        """Observations to act on now, in order: (stamp, observation, starts_episode)."""
        out = []
        while self.pending:
            stamp, obs, arrived = self.pending[0]
            ended = self.final.get(stamp)
            if not self.records_seen:
                decision = "act"
            elif ended is True:
                decision = "skip"
            elif ended is False:
                decision = "act"
            elif self.after_final is not None and stamp > self.after_final:
                decision = "start"
            elif now_ns - arrived > self.timeout_ns:
                decision = "act"
            else:
                break
            self.pending.popleft()
            self.last_stamp = max(self.last_stamp, stamp)
            if decision == "skip":
                continue
            starts = decision == "start"
            if starts:
                self.after_final = None
            out.append((stamp, obs, starts))
        return out


class PolicyNode(Node):
    def __init__(self, **node_options) -> None:
        super().__init__("policy_node", **node_options)  # options: an in-process test's context, parameters
        for name, default in PARAMETERS.items():
            self.declare_parameter(name, default)
        threads = int(self.get_parameter("torch_threads").value)
        if threads < 0:
            raise NodeConfigError(f"policy_node: parameter 'torch_threads' must be >= 0, got {threads}")
        if threads:  # one image at a time: more threads only add synchronisation (p50 13 ms vs 3 ms here)
            torch.set_num_threads(threads)
        path = self.get_parameter("checkpoint").value
        if not path:
            raise NodeConfigError("policy_node: parameter 'checkpoint' is required (a policy.pt from nac-train "
                                  "or a policy.onnx from nac-export)")
        image_fit = str(self.get_parameter("image_fit").value)
        self.image_transport = str(self.get_parameter("image_transport").value)
        try:
            if image_fit:
                check_fit(image_fit)
        except ImageFormatError as exc:
            raise NodeConfigError(f"policy_node: parameter {exc}") from exc
        if self.image_transport not in IMAGE_TRANSPORTS:
            raise NodeConfigError(f"policy_node: parameter 'image_transport' must be raw or compressed, "
                                  f"got {self.image_transport!r}")
        self.policy, self.runtime = self._load(path, int(self.get_parameter("seed").value), threads)
        trained_fit = self.policy.spec.image_fit or DEFAULT_IMAGE_FIT
        self.image_fit = image_fit or trained_fit
        if self.policy.spec.mode == "pixels" and self.image_fit != trained_fit:
            self.get_logger().warning(f"image_fit:={self.image_fit}, but {path} was trained on frames made square "
                                      f"by {trained_fit}: the policy sees other pixels than in training")
        self.online = self._open_learner(path) if self.get_parameter("learn").value else None
        if self.online is not None and threads:
            torch.set_num_threads(threads)  # the Learner set its training threads; acting and learning get one each
        self.sample = bool(self.get_parameter("sample").value)
        self.wait_for_subscribers = int(self.get_parameter("wait_for_subscribers").value)
        self.drive = bool(self.get_parameter("drive").value)
        self.setpoint = 0.0
        self.applied_setpoints: dict[int, float] = {}  # next-observation stamp -> the set-point its step applied
        self.track: Track | None = None
        self.gate = ObservationGate()
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.05, self._release, clock=self.steady)  # acts on observations that timed out
        self._create_interfaces()
        spec = self.policy.spec
        mode = ("sampling π_Q" if self.sample else "greedy") + ("" if self.drive else f", advising on {topics.POLICY_ACTION.name}")
        if self.online is not None:
            mode = f"learning into {self.online.learner.out_dir}, acting by its exploration policy"
        camera = (f", camera {self.image_transport} {spec.image_size}x{spec.image_size} mono8 by {self.image_fit}"
                  if spec.mode == "pixels" else "")
        self.get_logger().info(f"policy_node ready: {path} ({spec.mode} observations, {mode}, {self.runtime}{camera})")

    def _create_interfaces(self) -> None:
        if self.drive:
            self.pub_action = self.create_publisher(UInt8, topics.CMD_ACTION.name, profile(topics.CMD_ACTION))
            self.pub_twist = self.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
            self.listeners = self.pub_twist
        else:  # a coach (the cockpit's coach mode) decides what goes to cmd_vel
            self.pub_advice = self.create_publisher(String, topics.POLICY_ACTION.name, profile(topics.POLICY_ACTION))
            self.listeners = self.pub_advice
            self.last_advice: String | None = None
            # The real-time sim waits while nobody drives, and no new observation means no new advice:
            # the latest is sent again, so a coach can tell a waiting policy from a stopped one.
            self.create_timer(ADVICE_REPEAT_S, self._repeat_advice, clock=self.steady)
        self.create_subscription(String, topics.EPISODE_STEP.name, self._on_episode_step, profile(topics.EPISODE_STEP))
        spec = self.policy.spec
        self.pub_input = None
        if spec.mode == "pixels":
            camera = topics.IMAGE_COMPRESSED if self.image_transport == "compressed" else topics.IMAGE
            msgtype = CompressedImage if self.image_transport == "compressed" else Image
            self.create_subscription(msgtype, camera.name, self._on_image, profile(camera))
            if self.get_parameter("publish_input").value:
                self.pub_input = self.create_publisher(Image, INPUT_IMAGE_TOPIC, 10)
        else:
            self.create_subscription(String, topics.TRACK_DESCRIPTION.name, self._on_track, profile(topics.TRACK_DESCRIPTION))
            self.create_subscription(Odometry, topics.ODOM.name, self._on_odom, profile(topics.ODOM))

    @staticmethod
    def _load(path: str, seed: int, threads: int) -> tuple[Policy, str]:
        """(policy, runtime name): a policy.pt through torch, an exported .onnx through onnxruntime."""
        if path.endswith(".onnx"):
            from nac_ros.learning.export import ExportError, load_onnx_policy  # onnxruntime only when asked for

            try:
                return load_onnx_policy(path, seed=seed, threads=threads)[0], "onnxruntime"
            except ExportError as exc:
                raise NodeConfigError(f"policy_node: cannot load checkpoint: {exc}") from exc
        try:
            return Policy.from_checkpoint(path, seed=seed), "torch"
        except (CheckpointError, ValueError, OSError) as exc:
            raise NodeConfigError(f"policy_node: cannot load checkpoint: {exc}") from exc

    def _open_learner(self, path: str):
        from nac_ros.learning.online import open_online_learner  # the learner's imports only when learning

        if path.endswith(".onnx"):
            raise NodeConfigError("policy_node: learn:=true needs the policy.pt of a nac-train run, not an ONNX file")
        learn_dir = str(self.get_parameter("learn_dir").value) or str(Path(path).parent / "ros_finetune")
        steps, lag = int(self.get_parameter("learn_steps").value), int(self.get_parameter("max_update_lag").value)
        if steps < 0:
            raise NodeConfigError(f"policy_node: parameter 'learn_steps' must be >= 0, got {steps}")
        if lag < 1:
            raise NodeConfigError(f"policy_node: parameter 'max_update_lag' must be >= 1, got {lag}")
        try:
            return open_online_learner(path, learn_dir, steps, log=info_log(self), max_lag=lag)
        except (CheckpointError, ValueError, OSError) as exc:
            raise NodeConfigError(f"policy_node: cannot learn: {exc}") from exc

    def close(self) -> None:
        """Ctrl-C / SIGTERM: the learner learns what is queued and writes its checkpoint."""
        if self.online is not None:
            self.online.close()

    # --- inputs ----------------------------------------------------------------------------
    def _on_episode_step(self, msg: String) -> None:
        try:
            record = parse_step_record(msg.data)
        except RecordError as exc:
            self.get_logger().warn(f"ignoring an episode/step message: {exc}", throttle_duration_sec=5.0)
            return
        if self.online is not None:
            self.online.record(record)
        ended = record.get("terminated", False) or record.get("truncated", False)
        self.gate.record(int(record["next_obs_stamp_ns"]), ended)
        if not self.drive:  # someone else may have driven this step: its set-point is the sim's
            self.applied_setpoints[int(record["next_obs_stamp_ns"])] = (
                0.0 if ended else actions.clamp_speed_setpoint(record["linear_x"]))
            while len(self.applied_setpoints) > 256:
                self.applied_setpoints.pop(next(iter(self.applied_setpoints)))
        self._release()

    def _on_track(self, msg: String) -> None:
        try:
            track = track_from_message(msg.data)
        except ValueError as exc:  # RecordError from the parse, ValueError naming the field from the bounds
            waiting = " (still waiting for a usable one)" if self.track is None else " (keeping the one before)"
            self.get_logger().warn(f"cannot use track/description: {exc}{waiting}", throttle_duration_sec=5.0)
            return
        self.track = track
        if self.online is not None:
            self.online.set_track(self.track)

    def _on_image(self, msg: Image | CompressedImage) -> None:
        try:  # a CompressedImage's size is read from its header and checked before decoding
            frame = frame_from_message(msg, self.policy.spec.image_size, self.image_fit)
        except ImageFormatError as exc:
            self.get_logger().warn(f"dropping camera image: {exc}", throttle_duration_sec=5.0)
            return
        if self.pub_input is not None:
            self._publish_input(msg.header, frame)
        if self.online is not None:
            self.online.observe(stamp_ns(msg.header), frame)
        self._offer(stamp_ns(msg.header), frame)

    def _publish_input(self, header, frame) -> None:
        out = Image()
        out.header = header
        out.height, out.width = frame.shape
        out.encoding, out.step, out.data = "mono8", frame.shape[1], frame.tobytes()
        self.pub_input.publish(out)

    def _on_odom(self, msg: Odometry) -> None:
        if self.track is None:
            self.get_logger().warn("waiting for track/description before acting on odom", throttle_duration_sec=5.0)
            return
        try:
            pose = odometry_on_track(msg, self.track)
        except RecordError as exc:
            self.get_logger().warn(f"dropping odometry: {exc}", throttle_duration_sec=5.0)
            return
        if self.online is not None:
            self.online.observe(stamp_ns(msg.header), pose)
        self._offer(stamp_ns(msg.header), pose)

    def _offer(self, stamp: int, observation) -> None:
        status = self.gate.offer(stamp, observation, self.steady.now().nanoseconds)
        if status == "ahead":
            self.get_logger().warn(f"dropping an observation stamped {stamp} ns: more than an hour after the newest",
                                   throttle_duration_sec=5.0)
        elif status == "restart":
            self.get_logger().info(f"observation stamps went back to {stamp} ns: a new stream, a new episode")
            self.policy.start_episode()
            self.setpoint = 0.0
            if self.online is not None:
                self.online.restart()
                self.online.start_episode()
        self._release()

    def _release(self) -> None:
        waiting = self.listeners.get_subscription_count()
        if waiting < self.wait_for_subscribers:
            self.gate.keep_newest()  # the newest observation is acted on once someone listens
            self.get_logger().info(f"waiting for {self.wait_for_subscribers} {self.listeners.topic_name} subscriber(s), "
                                   f"{waiting} so far", throttle_duration_sec=5.0)
            return
        for stamp, obs, starts_episode in self.gate.ready(self.steady.now().nanoseconds):
            if starts_episode:
                self.policy.start_episode()
                self.setpoint = 0.0
                if self.online is not None:
                    self.online.start_episode()
            if not self.drive:
                self.setpoint = self.applied_setpoints.get(stamp, self.setpoint)
            if self.policy.spec.mode == "state":
                x, y, yaw, speed = obs  # the set-point is the one in force when acting
                obs = state_observation(self.track, x, y, yaw, speed, self.setpoint)
            self._act(obs, stamp)

    # --- output ------------------------------------------------------------------------------
    def _act(self, obs, stamp: int) -> None:
        decision = None
        if self.online is not None:
            action = self.online.act(obs, stamp)
        else:
            decision = self.policy.decide(obs, sample=self.sample)
            action = decision.action
        if not self.drive:
            advice = schema.advice_record(stamp, action, decision and decision.prob, decision and decision.gap)
            self.last_advice = String(data=json.dumps(advice))
            self._repeat_advice()
            return
        twist = actions.action_to_twist(action, self.setpoint)
        self.setpoint = twist.linear_x
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(twist.linear_x), float(twist.angular_z)
        # the index first: the sim pairs it with the Twist
        self._publish(lambda: (self.pub_action.publish(UInt8(data=action)), self.pub_twist.publish(cmd)))

    def _repeat_advice(self) -> None:
        if self.last_advice is not None:
            self._publish(lambda: self.pub_advice.publish(self.last_advice))

    def _publish(self, send) -> None:
        try:
            send()
        except RCLError:
            if self.context.ok():
                raise
            # Ctrl-C / SIGTERM shut the context down while this callback ran: nothing left to command



def main(args=None) -> int:
    return run_node(PolicyNode, args, on_shutdown=lambda n: n.close())


if __name__ == "__main__":
    raise SystemExit(main())
