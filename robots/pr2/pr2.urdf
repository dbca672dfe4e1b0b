<?xml version="1.0"?>
<!--
  Willow Garage PR2, written by the inteliplan team for planning.
  Joint origins, axes and limits follow the public PR2 description (pr2.urdf, BSD); collision
  shapes are primitives (boxes, capsules, spheres), sized from the published dimensions: no meshes.
  The planar base is three virtual joints (x, y, yaw); the right arm is the manipulator; the left
  arm is held in the standard tucked pose, so its joints are fixed here at those angles
  (shoulder pan 0.06, lift 1.25, upper-arm roll 1.79, elbow -1.68, forearm roll -1.73,
  wrist flex -0.10).
-->
<robot name="pr2">
  <link name="world"/>
  <link name="base_x_link"/>
  <link name="base_y_link"/>
  <joint name="base_x_joint" type="prismatic">
    <parent link="world"/>
    <child link="base_x_link"/>
    <axis xyz="1 0 0"/>
    <limit lower="-20" upper="20" effort="100" velocity="1.0"/>
  </joint>
  <joint name="base_y_joint" type="prismatic">
    <parent link="base_x_link"/>
    <child link="base_y_link"/>
    <axis xyz="0 1 0"/>
    <limit lower="-20" upper="20" effort="100" velocity="1.0"/>
  </joint>
  <joint name="base_yaw_joint" type="continuous">
    <parent link="base_y_link"/>
    <child link="base_footprint"/>
    <axis xyz="0 0 1"/>
    <limit effort="100" velocity="1.0"/>
  </joint>
  <link name="base_footprint"/>

  <joint name="base_footprint_joint" type="fixed">
    <origin xyz="0 0 0.051" rpy="0 0 0"/>
    <parent link="base_footprint"/>
    <child link="base_link"/>
  </joint>
  <!-- the base: 0.668 m square, 0.30 m high (wheels included) -->
  <link name="base_link">
    <collision>
      <origin xyz="0 0 0.10" rpy="0 0 0"/>
      <geometry><box size="0.668 0.668 0.30"/></geometry>
    </collision>
  </link>

  <joint name="torso_lift_joint" type="prismatic">
    <origin xyz="-0.05 0 0.739675" rpy="0 0 0"/>
    <parent link="base_link"/>
    <child link="torso_lift_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0115" upper="0.305" effort="10000" velocity="0.013"/>
  </joint>
  <!-- the spine column behind the shoulders -->
  <link name="torso_lift_link">
    <collision>
      <origin xyz="-0.14 0 -0.30" rpy="0 0 0"/>
      <geometry><box size="0.26 0.34 0.80"/></geometry>
    </collision>
  </link>

  <joint name="head_pan_joint" type="revolute">
    <origin xyz="-0.01707 0.0 0.38145" rpy="0 0 0"/>
    <parent link="torso_lift_link"/>
    <child link="head_pan_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.857" upper="2.857" effort="6" velocity="6"/>
  </joint>
  <link name="head_pan_link"/>
  <joint name="head_tilt_joint" type="revolute">
    <origin xyz="0.068 0 0" rpy="0 0 0"/>
    <parent link="head_pan_link"/>
    <child link="head_tilt_link"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.3712" upper="1.29626" effort="100" velocity="5"/>
  </joint>
  <link name="head_tilt_link">
    <collision>
      <origin xyz="0.02 0 0.05" rpy="0 0 0"/>
      <geometry><box size="0.14 0.26 0.14"/></geometry>
    </collision>
  </link>
  <!-- camera frame: x forward, z up (a planning convention, not the optical one) -->
  <joint name="head_camera_joint" type="fixed">
    <origin xyz="0.0232 0 0.0645" rpy="0 0 0"/>
    <parent link="head_tilt_link"/>
    <child link="head_camera_link"/>
  </joint>
  <link name="head_camera_link"/>

  <!-- right arm: the manipulator -->
  <joint name="r_shoulder_pan_joint" type="revolute">
    <origin xyz="0.0 -0.188 0.0" rpy="0 0 0"/>
    <parent link="torso_lift_link"/>
    <child link="r_shoulder_pan_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.1353981634" upper="0.564601836603" effort="30" velocity="2.088"/>
  </joint>
  <link name="r_shoulder_pan_link">
    <collision>
      <origin xyz="0 0 -0.10" rpy="0 0 0"/>
      <geometry><capsule radius="0.11" length="0.20"/></geometry>
    </collision>
  </link>
  <joint name="r_shoulder_lift_joint" type="revolute">
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
    <parent link="r_shoulder_pan_link"/>
    <child link="r_shoulder_lift_link"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.3536" upper="1.2963" effort="30" velocity="2.082"/>
  </joint>
  <link name="r_shoulder_lift_link"/>
  <joint name="r_upper_arm_roll_joint" type="revolute">
    <parent link="r_shoulder_lift_link"/>
    <child link="r_upper_arm_link"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.75" upper="0.65" effort="30" velocity="3.27"/>
  </joint>
  <!-- upper arm: 0.4 m to the elbow -->
  <link name="r_upper_arm_link">
    <collision>
      <origin xyz="0.22 0 0" rpy="0 1.5707963268 0"/>
      <geometry><capsule radius="0.07" length="0.30"/></geometry>
    </collision>
  </link>
  <joint name="r_elbow_flex_joint" type="revolute">
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <parent link="r_upper_arm_link"/>
    <child link="r_elbow_flex_link"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.1213" upper="-0.15" effort="30" velocity="3.3"/>
  </joint>
  <link name="r_elbow_flex_link"/>
  <joint name="r_forearm_roll_joint" type="continuous">
    <parent link="r_elbow_flex_link"/>
    <child link="r_forearm_link"/>
    <axis xyz="1 0 0"/>
    <limit effort="30" velocity="3.6"/>
  </joint>
  <!-- forearm: 0.321 m to the wrist -->
  <link name="r_forearm_link">
    <collision>
      <origin xyz="0.17 0 0" rpy="0 1.5707963268 0"/>
      <geometry><capsule radius="0.05" length="0.24"/></geometry>
    </collision>
  </link>
  <joint name="r_wrist_flex_joint" type="revolute">
    <origin xyz="0.321 0 0" rpy="0 0 0"/>
    <parent link="r_forearm_link"/>
    <child link="r_wrist_flex_link"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.994" upper="-0.1" effort="10" velocity="3.078"/>
  </joint>
  <link name="r_wrist_flex_link"/>
  <joint name="r_wrist_roll_joint" type="continuous">
    <parent link="r_wrist_flex_link"/>
    <child link="r_wrist_roll_link"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" velocity="3.6"/>
  </joint>
  <!-- palm and fingers, up to the tool frame 0.18 m ahead -->
  <link name="r_wrist_roll_link">
    <collision>
      <origin xyz="0.09 0 0" rpy="0 1.5707963268 0"/>
      <geometry><capsule radius="0.04" length="0.10"/></geometry>
    </collision>
  </link>
  <joint name="r_gripper_tool_joint" type="fixed">
    <origin xyz="0.18 0 0" rpy="0 0 0"/>
    <parent link="r_wrist_roll_link"/>
    <child link="r_gripper_tool_frame"/>
  </joint>
  <link name="r_gripper_tool_frame"/>

  <!-- left arm, fixed in the tucked pose -->
  <joint name="l_shoulder_pan_joint" type="fixed">
    <origin xyz="0.0 0.188 0.0" rpy="0 0 0.06024"/>
    <parent link="torso_lift_link"/>
    <child link="l_shoulder_pan_link"/>
  </joint>
  <link name="l_shoulder_pan_link">
    <collision>
      <origin xyz="0 0 -0.10" rpy="0 0 0"/>
      <geometry><capsule radius="0.11" length="0.20"/></geometry>
    </collision>
  </link>
  <joint name="l_shoulder_lift_joint" type="fixed">
    <origin xyz="0.1 0 0" rpy="0 1.24853 0"/>
    <parent link="l_shoulder_pan_link"/>
    <child link="l_shoulder_lift_link"/>
  </joint>
  <link name="l_shoulder_lift_link"/>
  <joint name="l_upper_arm_roll_joint" type="fixed">
    <origin xyz="0 0 0" rpy="1.78907 0 0"/>
    <parent link="l_shoulder_lift_link"/>
    <child link="l_upper_arm_link"/>
  </joint>
  <link name="l_upper_arm_link">
    <collision>
      <origin xyz="0.22 0 0" rpy="0 1.5707963268 0"/>
      <geometry><capsule radius="0.07" length="0.30"/></geometry>
    </collision>
  </link>
  <joint name="l_elbow_flex_joint" type="fixed">
    <origin xyz="0.4 0 0" rpy="0 -1.68339 0"/>
    <parent link="l_upper_arm_link"/>
    <child link="l_elbow_flex_link"/>
  </joint>
  <link name="l_elbow_flex_link"/>
  <joint name="l_forearm_roll_joint" type="fixed">
    <origin xyz="0 0 0" rpy="-1.73434 0 0"/>
    <parent link="l_elbow_flex_link"/>
    <child link="l_forearm_link"/>
  </joint>
  <link name="l_forearm_link">
    <collision>
      <origin xyz="0.17 0 0" rpy="0 1.5707963268 0"/>
      <geometry><capsule radius="0.05" length="0.24"/></geometry>
    </collision>
  </link>
  <joint name="l_wrist_flex_joint" type="fixed">
    <origin xyz="0.321 0 0" rpy="0 -0.09621 0"/>
    <parent link="l_forearm_link"/>
    <child link="l_wrist_flex_link"/>
  </joint>
  <link name="l_wrist_flex_link">
    <collision>
      <origin xyz="0.09 0 0" rpy="0 1.5707963268 0"/>
      <geometry><capsule radius="0.035" length="0.10"/></geometry>
    </collision>
  </link>
</robot>
