//! The `ros2msg` definitions of the messages the bridge sends and receives (`msgs`), as ROS 2
//! bag tools and Foxglove read an MCAP channel's schema: the type's fields, then each type it
//! uses after a line of 80 `=` and `MSG: package/Type`. Written from the field lists in `msgs`
//! (the same order: the CDR layout); constants are left out, as decoding needs none.

/// Each type's fields, by its full name.
const DEFINITIONS: &[(&str, &str)] = &[
    ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n"),
    (
        "builtin_interfaces/msg/Duration",
        "int32 sec\nuint32 nanosec\n",
    ),
    (
        "std_msgs/msg/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    (
        "geometry_msgs/msg/Vector3",
        "float64 x\nfloat64 y\nfloat64 z\n",
    ),
    (
        "geometry_msgs/msg/Point",
        "float64 x\nfloat64 y\nfloat64 z\n",
    ),
    (
        "geometry_msgs/msg/Quaternion",
        "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    ),
    (
        "geometry_msgs/msg/Pose",
        "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    ),
    (
        "geometry_msgs/msg/PoseStamped",
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    ),
    (
        "geometry_msgs/msg/PoseWithCovariance",
        "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    ),
    (
        "geometry_msgs/msg/Transform",
        "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    ),
    (
        "geometry_msgs/msg/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    ),
    (
        "geometry_msgs/msg/Twist",
        "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    ),
    (
        "tf2_msgs/msg/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "sensor_msgs/msg/JointState",
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
    ),
    (
        "vision_msgs/msg/ObjectHypothesis",
        "string class_id\nfloat64 score\n",
    ),
    (
        "vision_msgs/msg/ObjectHypothesisWithPose",
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    ),
    (
        "vision_msgs/msg/BoundingBox3D",
        "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    ),
    (
        "vision_msgs/msg/Detection3D",
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox3D bbox\nstring id\n",
    ),
    (
        "vision_msgs/msg/Detection3DArray",
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
    ),
    (
        "trajectory_msgs/msg/JointTrajectoryPoint",
        "float64[] positions\nfloat64[] velocities\nfloat64[] accelerations\nfloat64[] effort\nbuiltin_interfaces/Duration time_from_start\n",
    ),
    (
        "trajectory_msgs/msg/JointTrajectory",
        "std_msgs/Header header\nstring[] joint_names\ntrajectory_msgs/JointTrajectoryPoint[] points\n",
    ),
    (
        "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint",
        "geometry_msgs/Transform[] transforms\ngeometry_msgs/Twist[] velocities\ngeometry_msgs/Twist[] accelerations\nbuiltin_interfaces/Duration time_from_start\n",
    ),
    (
        "trajectory_msgs/msg/MultiDOFJointTrajectory",
        "std_msgs/Header header\nstring[] joint_names\ntrajectory_msgs/MultiDOFJointTrajectoryPoint[] points\n",
    ),
    (
        "control_msgs/msg/JointTolerance",
        "string name\nfloat64 position\nfloat64 velocity\nfloat64 acceleration\n",
    ),
    (
        "control_msgs/msg/JointComponentTolerance",
        "string joint_name\nuint16 component\nfloat64 position\nfloat64 velocity\nfloat64 acceleration\n",
    ),
    (
        "control_msgs/action/FollowJointTrajectory_Goal",
        "trajectory_msgs/JointTrajectory trajectory\ntrajectory_msgs/MultiDOFJointTrajectory multi_dof_trajectory\ncontrol_msgs/JointTolerance[] path_tolerance\ncontrol_msgs/JointComponentTolerance[] component_path_tolerance\ncontrol_msgs/JointTolerance[] goal_tolerance\ncontrol_msgs/JointComponentTolerance[] component_goal_tolerance\nbuiltin_interfaces/Duration goal_time_tolerance\n",
    ),
    (
        "control_msgs/action/FollowJointTrajectory_Result",
        "int32 error_code\nstring error_string\n",
    ),
    (
        "control_msgs/action/FollowJointTrajectory_Feedback",
        "std_msgs/Header header\nstring[] joint_names\ntrajectory_msgs/JointTrajectoryPoint desired\ntrajectory_msgs/JointTrajectoryPoint actual\ntrajectory_msgs/JointTrajectoryPoint error\nstring[] multi_dof_joint_names\ntrajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_desired\ntrajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_actual\ntrajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_error\n",
    ),
    (
        "control_msgs/msg/GripperCommand",
        "float64 position\nfloat64 max_effort\n",
    ),
    (
        "control_msgs/action/GripperCommand_Goal",
        "control_msgs/GripperCommand command\n",
    ),
    (
        "control_msgs/action/GripperCommand_Result",
        "float64 position\nfloat64 effort\nbool stalled\nbool reached_goal\n",
    ),
    (
        "nav2_msgs/action/NavigateToPose_Goal",
        "geometry_msgs/PoseStamped pose\nstring behavior_tree\n",
    ),
    (
        "nav2_msgs/action/NavigateToPose_Result",
        "uint16 error_code\nstring error_msg\n",
    ),
    (
        "nav2_msgs/action/NavigateToPose_Feedback",
        "geometry_msgs/PoseStamped current_pose\nbuiltin_interfaces/Duration navigation_time\nbuiltin_interfaces/Duration estimated_time_remaining\nint16 number_of_recoveries\nfloat32 distance_remaining\n",
    ),
];

/// The fields of `name` (`pkg/msg/Type`, `pkg/action/Type`, or the short `pkg/Type` of a
/// message).
fn fields(name: &str) -> Option<&'static str> {
    let full = match name.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, ty] => format!("{pkg}/msg/{ty}"),
        _ => name.to_string(),
    };
    DEFINITIONS
        .iter()
        .find(|(n, _)| *n == full)
        .map(|(_, f)| *f)
}

/// The types a definition's fields name (not the primitive ones), in order.
fn used(fields: &str) -> impl Iterator<Item = &str> {
    fields.lines().filter_map(|l| {
        let ty = l.split_whitespace().next()?;
        let ty = ty.split('[').next()?;
        ty.contains('/').then_some(ty)
    })
}

/// `name`'s `ros2msg` schema: its fields, then every type it uses, each once; `None` for a type
/// the bridge does not know.
pub fn definition(name: &str) -> Option<String> {
    let mut out = fields(name)?.to_string();
    let mut done: Vec<String> = Vec::new();
    let mut todo: Vec<String> = used(&out).map(str::to_string).collect();
    while let Some(t) = todo.first().cloned() {
        todo.remove(0);
        if done.contains(&t) {
            continue;
        }
        let f = fields(&t)?;
        out.push_str(&"=".repeat(80));
        out.push_str(&format!("\nMSG: {t}\n{f}"));
        todo.extend(used(f).map(str::to_string));
        done.push(t);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_type_s_definition_names_only_types_it_defines() {
        for (name, _) in DEFINITIONS {
            let d = definition(name).unwrap_or_else(|| panic!("{name}"));
            assert!(d.ends_with('\n'), "{name}");
        }
        let d = definition("sensor_msgs/msg/JointState").unwrap();
        assert!(
            d.starts_with("std_msgs/Header header\nstring[] name\n"),
            "{d}"
        );
        assert!(d.contains("\nMSG: std_msgs/Header\n"), "{d}");
        assert!(
            d.contains("\nMSG: builtin_interfaces/Time\nint32 sec\n"),
            "{d}"
        );
        // Each used type once.
        let d = definition("control_msgs/action/FollowJointTrajectory_Feedback").unwrap();
        assert_eq!(
            d.matches("MSG: trajectory_msgs/JointTrajectoryPoint\n")
                .count(),
            1
        );
        assert!(definition("nav_msgs/msg/Odometry").is_none());
    }
}
