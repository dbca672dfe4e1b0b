"""A third-party DDS participant (Eclipse Cyclone DDS, through its Python binding) standing in
for a ROS 2 robot, written only from the ROS 2 conventions: topics `rt/<name>`, services
`rq/<name>Request` / `rr/<name>Reply`, types `<package>::msg::dds_::<Type>_`, and the message
layouts of ROS 2 Jazzy. It publishes joint states and a detection, then waits for a
FollowJointTrajectory goal on the action's send_goal service and prints, as JSON, what it read.

Run by tests/suite/ros2.rs: python cyclone_peer.py DOMAIN JOINT_NAMES_JSON POSITIONS_JSON
"""

import json
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
import cyclonedds.idl.types as t
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: t.sequence[str]
    position: t.sequence[t.float64]
    velocity: t.sequence[t.float64]
    effort: t.sequence[t.float64]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64
    y: t.float64
    z: t.float64
    w: t.float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Vector3
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: t.array[t.float64, 36]


@dataclass
class ObjectHypothesis(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesis_"):
    class_id: str
    score: t.float64


@dataclass
class ObjectHypothesisWithPose(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesisWithPose_"):
    hypothesis: ObjectHypothesis
    pose: PoseWithCovariance


@dataclass
class BoundingBox3D(IdlStruct, typename="vision_msgs::msg::dds_::BoundingBox3D_"):
    center: Pose
    size: Vector3


@dataclass
class Detection3D(IdlStruct, typename="vision_msgs::msg::dds_::Detection3D_"):
    header: Header
    results: t.sequence[ObjectHypothesisWithPose]
    bbox: BoundingBox3D
    id: str


@dataclass
class Detection3DArray(IdlStruct, typename="vision_msgs::msg::dds_::Detection3DArray_"):
    header: Header
    detections: t.sequence[Detection3D]


@dataclass
class JointTrajectoryPoint(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectoryPoint_"):
    positions: t.sequence[t.float64]
    velocities: t.sequence[t.float64]
    accelerations: t.sequence[t.float64]
    effort: t.sequence[t.float64]
    time_from_start: Duration


@dataclass
class JointTrajectory(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectory_"):
    header: Header
    joint_names: t.sequence[str]
    points: t.sequence[JointTrajectoryPoint]


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class MultiDOFJointTrajectoryPoint(IdlStruct, typename="trajectory_msgs::msg::dds_::MultiDOFJointTrajectoryPoint_"):
    transforms: t.sequence[Transform]
    velocities: t.sequence[Twist]
    accelerations: t.sequence[Twist]
    time_from_start: Duration


@dataclass
class MultiDOFJointTrajectory(IdlStruct, typename="trajectory_msgs::msg::dds_::MultiDOFJointTrajectory_"):
    header: Header
    joint_names: t.sequence[str]
    points: t.sequence[MultiDOFJointTrajectoryPoint]


@dataclass
class JointTolerance(IdlStruct, typename="control_msgs::msg::dds_::JointTolerance_"):
    name: str
    position: t.float64
    velocity: t.float64
    acceleration: t.float64


@dataclass
class JointComponentTolerance(IdlStruct, typename="control_msgs::msg::dds_::JointComponentTolerance_"):
    joint_name: str
    component: t.uint16
    position: t.float64
    velocity: t.float64
    acceleration: t.float64


@dataclass
class FollowJointTrajectoryGoal(IdlStruct, typename="control_msgs::action::dds_::FollowJointTrajectory_Goal_"):
    trajectory: JointTrajectory
    multi_dof_trajectory: MultiDOFJointTrajectory
    path_tolerance: t.sequence[JointTolerance]
    component_path_tolerance: t.sequence[JointComponentTolerance]
    goal_tolerance: t.sequence[JointTolerance]
    component_goal_tolerance: t.sequence[JointComponentTolerance]
    goal_time_tolerance: Duration


@dataclass
class UUID(IdlStruct, typename="unique_identifier_msgs::msg::dds_::UUID_"):
    uuid: t.array[t.uint8, 16]


@dataclass
class SendGoalRequest(IdlStruct, typename="control_msgs::action::dds_::FollowJointTrajectory_SendGoal_Request_"):
    goal_id: UUID
    goal: FollowJointTrajectoryGoal


@dataclass
class SendGoalResponse(IdlStruct, typename="control_msgs::action::dds_::FollowJointTrajectory_SendGoal_Response_"):
    accepted: bool
    stamp: Time


@dataclass
class GetResultRequest(IdlStruct, typename="control_msgs::action::dds_::FollowJointTrajectory_GetResult_Request_"):
    goal_id: UUID


@dataclass
class FollowJointTrajectoryResult(IdlStruct, typename="control_msgs::action::dds_::FollowJointTrajectory_Result_"):
    error_code: t.int32
    error_string: str


@dataclass
class GetResultResponse(IdlStruct, typename="control_msgs::action::dds_::FollowJointTrajectory_GetResult_Response_"):
    status: t.int8
    result: FollowJointTrajectoryResult


def now():
    s = time.time()
    return Time(sec=int(s), nanosec=int((s - int(s)) * 1e9))


def main():
    domain = int(sys.argv[1])
    names = json.loads(sys.argv[2])
    positions = json.loads(sys.argv[3])
    qos = Qos(
        Policy.Reliability.Reliable(duration(seconds=1)),
        Policy.Durability.Volatile,
        Policy.History.KeepLast(10),
    )
    dp = DomainParticipant(domain)
    states = DataWriter(dp, Topic(dp, "rt/joint_states", JointState), qos=qos)
    seen = DataWriter(dp, Topic(dp, "rt/detections", Detection3DArray), qos=qos)
    action = "whole_body_controller/follow_joint_trajectory/_action/"
    goals = DataReader(dp, Topic(dp, "rq/" + action + "send_goalRequest", SendGoalRequest), qos=qos)
    # The other ends of the services, so that the client sees a server (never answered); kept
    # referenced, or Python deletes them.
    server_ends = [
        DataWriter(dp, Topic(dp, "rr/" + action + "send_goalReply", SendGoalResponse), qos=qos),
        DataReader(dp, Topic(dp, "rq/" + action + "get_resultRequest", GetResultRequest), qos=qos),
        DataWriter(dp, Topic(dp, "rr/" + action + "get_resultReply", GetResultResponse), qos=qos),
    ]

    apple = Pose(position=Vector3(x=-0.3, y=0.1, z=0.80), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    frame = Detection3DArray(
        header=Header(stamp=now(), frame_id="map"),
        detections=[
            Detection3D(
                header=Header(stamp=now(), frame_id="map"),
                results=[
                    ObjectHypothesisWithPose(
                        hypothesis=ObjectHypothesis(class_id="apple", score=0.9),
                        pose=PoseWithCovariance(pose=apple, covariance=[0.0] * 36),
                    )
                ],
                bbox=BoundingBox3D(center=apple, size=Vector3(x=0.08, y=0.08, z=0.08)),
                id="apple",
            )
        ],
    )
    deadline = time.time() + 60
    while time.time() < deadline:
        states.write(JointState(header=Header(stamp=now(), frame_id=""), name=names,
                                position=positions, velocity=[], effort=[]))
        frame.header.stamp = now()
        seen.write(frame)
        for sample in goals.take(N=10):
            g = sample.goal.trajectory
            print(json.dumps({
                "goal_id": list(sample.goal_id.uuid),
                "frame_id": g.header.frame_id,
                "joint_names": list(g.joint_names),
                "points": [list(p.positions) for p in g.points],
                "times": [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in g.points],
            }), flush=True)
            return 0
        time.sleep(0.05)
    print(json.dumps({"error": "no goal came within 60 s", "ends": len(server_ends)}), flush=True)
    return 1


if __name__ == "__main__":
    sys.exit(main())
