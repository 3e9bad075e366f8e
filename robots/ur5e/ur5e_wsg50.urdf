<?xml version="1.0"?>
<!--
  UR5e with a Weiss WSG-50 parallel gripper, written for r2rgen from public numbers
  (see README "Robot descriptions" for the sources):
  - kinematics: UR5e DH table (Universal Robots, "parameters for calculations of
    kinematics and dynamics") in the joint layout of the public ROS 2 description
    (base_link yawed by pi from UR's DH base; every revolute axis is +z of its child);
  - visual geometry: cylinders with the radii of UR's "manually measured" primitive
    collision sizes and lengths from the public collision-mesh bounding boxes;
  - WSG-50: body box 0.146 x 0.0725 x 0.05 m, fingers 0.012 x 0.02 x 0.082 m,
    0-110 mm opening (55 mm per finger).
  Frames: tool0 = UR flange frame (z out of the flange); tcp = gripper tool centre
  point, 0.14 m along tool0 z, between the finger pads.
-->
<robot name="ur5e_wsg50">
  <material name="ur_blue"><color rgba="0.45 0.62 0.80 1"/></material>
  <material name="ur_grey"><color rgba="0.75 0.75 0.75 1"/></material>
  <material name="ur_dark"><color rgba="0.20 0.20 0.22 1"/></material>
  <material name="wsg_grey"><color rgba="0.55 0.57 0.60 1"/></material>
  <material name="finger"><color rgba="0.15 0.15 0.15 1"/></material>

  <link name="base_link"/>
  <link name="base_link_inertia">
    <visual>
      <origin xyz="0 0 0.0495" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0755" length="0.099"/></geometry>
      <material name="ur_grey"/>
    </visual>
  </link>
  <link name="shoulder_link">
    <visual>
      <origin xyz="0 0 -0.015" rpy="0 0 0"/>
      <geometry><cylinder radius="0.060" length="0.13"/></geometry>
      <material name="ur_blue"/>
    </visual>
  </link>
  <link name="upper_arm_link">
    <visual>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry><cylinder radius="0.060" length="0.16"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <visual>
      <origin xyz="-0.2125 0 0.138" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.054" length="0.425"/></geometry>
      <material name="ur_grey"/>
    </visual>
  </link>
  <link name="forearm_link">
    <visual>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.060" length="0.20"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <visual>
      <origin xyz="-0.1961 0 0.007" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.040" length="0.3922"/></geometry>
      <material name="ur_grey"/>
    </visual>
  </link>
  <link name="wrist_1_link">
    <visual>
      <origin xyz="0 0 -0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.17"/></geometry>
      <material name="ur_blue"/>
    </visual>
  </link>
  <link name="wrist_2_link">
    <visual>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.14"/></geometry>
      <material name="ur_blue"/>
    </visual>
  </link>
  <link name="wrist_3_link">
    <visual>
      <origin xyz="0 0 -0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 -0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0315" length="0.01"/></geometry>
      <material name="ur_dark"/>
    </visual>
  </link>
  <link name="flange"/>
  <link name="tool0"/>
  <link name="wsg50_body">
    <visual>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.01"/></geometry>
      <material name="ur_dark"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.04625" rpy="0 0 0"/>
      <geometry><box size="0.146 0.05 0.0725"/></geometry>
      <material name="wsg_grey"/>
    </visual>
  </link>
  <link name="wsg50_finger_left">
    <visual>
      <origin xyz="0.006 0 0.041" rpy="0 0 0"/>
      <geometry><box size="0.012 0.02 0.082"/></geometry>
      <material name="finger"/>
    </visual>
  </link>
  <link name="wsg50_finger_right">
    <visual>
      <origin xyz="0.006 0 0.041" rpy="0 0 0"/>
      <geometry><box size="0.012 0.02 0.082"/></geometry>
      <material name="finger"/>
    </visual>
  </link>
  <link name="tcp"/>

  <joint name="base_link-base_link_inertia" type="fixed">
    <parent link="base_link"/><child link="base_link_inertia"/>
    <origin xyz="0 0 0" rpy="0 0 3.141592653589793"/>
  </joint>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link_inertia"/><child link="shoulder_link"/>
    <origin xyz="0 0 0.1625" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150" velocity="3.141592653589793"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150" velocity="3.141592653589793"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="150" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/><child link="wrist_1_link"/>
    <origin xyz="-0.3922 0 0.1333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 -0.0997 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0.0996 0" rpy="1.5707963267948966 3.141592653589793 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_3-flange" type="fixed">
    <parent link="wrist_3_link"/><child link="flange"/>
    <origin xyz="0 0 0" rpy="0 -1.5707963267948966 -1.5707963267948966"/>
  </joint>
  <joint name="flange-tool0" type="fixed">
    <parent link="flange"/><child link="tool0"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 1.5707963267948966"/>
  </joint>
  <joint name="tool0-wsg50_body" type="fixed">
    <parent link="tool0"/><child link="wsg50_body"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="wsg50_finger_left_joint" type="prismatic">
    <parent link="wsg50_body"/><child link="wsg50_finger_left"/>
    <origin xyz="0 0 0.0825" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.055" effort="80" velocity="0.21"/>
  </joint>
  <joint name="wsg50_finger_right_joint" type="prismatic">
    <parent link="wsg50_body"/><child link="wsg50_finger_right"/>
    <origin xyz="0 0 0.0825" rpy="0 0 3.141592653589793"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.055" effort="80" velocity="0.21"/>
    <mimic joint="wsg50_finger_left_joint" multiplier="1" offset="0"/>
  </joint>
  <joint name="wsg50_body-tcp" type="fixed">
    <parent link="wsg50_body"/><child link="tcp"/>
    <origin xyz="0 0 0.14" rpy="0 0 0"/>
  </joint>
</robot>
