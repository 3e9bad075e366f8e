<?xml version="1.0"?>
<!--
  Mobile base of the UR5e rig, written for r2rgen: a wheeled chassis, a
  height-adjustable table column carrying the arm plate (prismatic joint "lift",
  travel given by rig.toml) and the exterior camera mast (behind the camera). Sizes are those of a
  typical AGV-mounted cobot cart (chassis 0.60 x 0.50 x 0.30 m); they only need
  to look right to a depth camera. Root frame mobile_base: on the floor, x forward.
-->
<robot name="ur5e_mobile_base">
  <material name="chassis"><color rgba="0.25 0.25 0.28 1"/></material>
  <material name="column"><color rgba="0.70 0.70 0.72 1"/></material>
  <material name="mast"><color rgba="0.30 0.30 0.30 1"/></material>
  <link name="mobile_base">
    <visual>
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <geometry><box size="0.60 0.50 0.30"/></geometry>
      <material name="chassis"/>
    </visual>
    <visual>
      <origin xyz="-0.36 -0.40 0.90" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02" length="1.20"/></geometry>
      <material name="mast"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.45" rpy="0 0 0"/>
      <geometry><box size="0.26 0.26 0.30"/></geometry>
      <material name="column"/>
    </visual>
  </link>
  <link name="lift_link">
    <visual>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <geometry><box size="0.22 0.22 0.30"/></geometry>
      <material name="column"/>
    </visual>
    <visual>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><box size="0.40 0.40 0.02"/></geometry>
      <material name="chassis"/>
    </visual>
  </link>
  <joint name="lift" type="prismatic">
    <parent link="mobile_base"/><child link="lift_link"/>
    <origin xyz="0 0 0.85" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.15" upper="0.15" effort="1000" velocity="0.05"/>
  </joint>
</robot>
