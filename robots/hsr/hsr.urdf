<?xml version="1.0"?>
<!--
  Toyota HSR (HSR-B), written by the inteliplan team for planning.
  Joint origins, axes and limits follow the public HSR-B description (hsrb4s); every link's
  collision is a primitive (cylinder, sphere, box): no meshes. The planar base is three virtual
  joints (x, y, yaw) in front of the real chain, as the InteLiPlan thesis models it.
-->
<robot name="hsr">
  <link name="world"/>
  <link name="base_x_link"/>
  <link name="base_y_link"/>
  <joint name="base_x_joint" type="prismatic">
    <parent link="world"/>
    <child link="base_x_link"/>
    <axis xyz="1 0 0"/>
    <limit lower="-20" upper="20" effort="100" velocity="0.22"/>
  </joint>
  <joint name="base_y_joint" type="prismatic">
    <parent link="base_x_link"/>
    <child link="base_y_link"/>
    <axis xyz="0 1 0"/>
    <limit lower="-20" upper="20" effort="100" velocity="0.22"/>
  </joint>
  <joint name="base_yaw_joint" type="continuous">
    <parent link="base_y_link"/>
    <child link="base_link"/>
    <axis xyz="0 0 1"/>
    <limit effort="100" velocity="1.8"/>
  </joint>

  <link name="base_link">
    <collision>
      <origin xyz="0 0 0.14" rpy="0 0 0"/>
      <geometry><cylinder radius="0.215" length="0.28"/></geometry>
    </collision>
  </link>

  <joint name="torso_lift_joint" type="prismatic">
    <origin xyz="0 0 0.752" rpy="0 0 0"/>
    <parent link="base_link"/>
    <child link="torso_lift_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.345" effort="300" velocity="0.1"/>
    <mimic joint="arm_lift_joint" multiplier="0.5"/>
  </joint>
  <link name="torso_lift_link">
    <collision>
      <origin xyz="-0.05 0 -0.29" rpy="0 0 0"/>
      <geometry><box size="0.16 0.18 0.56"/></geometry>
    </collision>
  </link>

  <joint name="head_pan_joint" type="revolute">
    <parent link="torso_lift_link"/>
    <child link="head_pan_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.84" upper="1.75" effort="100" velocity="1.0"/>
  </joint>
  <link name="head_pan_link"/>
  <joint name="head_tilt_joint" type="revolute">
    <origin xyz="0.02 0 0" rpy="0 0 0"/>
    <parent link="head_pan_link"/>
    <child link="head_tilt_link"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.57" upper="0.52" effort="100" velocity="1.0"/>
  </joint>
  <link name="head_tilt_link">
    <collision>
      <origin xyz="-0.03 0 0.12" rpy="0 0 0"/>
      <geometry><sphere radius="0.11"/></geometry>
    </collision>
  </link>
  <!-- camera frame: x forward, z up (we keep a planning convention, not the optical one) -->
  <joint name="head_rgbd_sensor_joint" type="fixed">
    <origin xyz="-0.079796 0.022 0.215172" rpy="0 0 0"/>
    <parent link="head_tilt_link"/>
    <child link="head_rgbd_sensor_link"/>
  </joint>
  <link name="head_rgbd_sensor_link"/>

  <joint name="arm_lift_joint" type="prismatic">
    <origin xyz="0 0 0.340" rpy="0 0 0"/>
    <parent link="base_link"/>
    <child link="arm_lift_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.69" effort="300" velocity="0.2"/>
  </joint>
  <link name="arm_lift_link">
    <collision>
      <origin xyz="0.07 0.04 0" rpy="0 0 0"/>
      <geometry><box size="0.16 0.12 0.12"/></geometry>
    </collision>
  </link>
  <joint name="arm_flex_joint" type="revolute">
    <origin xyz="0.141 0.078 0" rpy="0 0 0"/>
    <parent link="arm_lift_link"/>
    <child link="arm_flex_link"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.62" upper="0" effort="100" velocity="1.2"/>
  </joint>
  <link name="arm_flex_link">
    <collision>
      <origin xyz="0 0 0.17" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.34"/></geometry>
    </collision>
  </link>
  <joint name="arm_roll_joint" type="revolute">
    <origin xyz="0.005 0 0.345" rpy="0 0 0"/>
    <parent link="arm_flex_link"/>
    <child link="arm_roll_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.09" upper="3.84" effort="100" velocity="2.0"/>
  </joint>
  <link name="arm_roll_link">
    <collision>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
    </collision>
  </link>
  <joint name="wrist_flex_joint" type="revolute">
    <parent link="arm_roll_link"/>
    <child link="wrist_flex_link"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.92" upper="1.22" effort="100" velocity="1.5"/>
  </joint>
  <link name="wrist_flex_link">
    <collision>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
    </collision>
  </link>
  <joint name="wrist_roll_joint" type="revolute">
    <parent link="wrist_flex_link"/>
    <child link="wrist_roll_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.92" upper="3.67" effort="100" velocity="1.5"/>
  </joint>
  <link name="wrist_roll_link">
    <collision>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><box size="0.1 0.14 0.09"/></geometry>
    </collision>
  </link>
  <!-- palm frame: z is the approach direction of the gripper -->
  <joint name="hand_palm_joint" type="fixed">
    <origin xyz="0.012 0 0.1405" rpy="0 0 3.14159265359"/>
    <parent link="wrist_roll_link"/>
    <child link="hand_palm_link"/>
  </joint>
  <link name="hand_palm_link">
    <collision>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.04 0.12 0.06"/></geometry>
    </collision>
  </link>
</robot>
