<?xml version="1.0"?>
<!--
  Mobile-ALOHA-style omnidirectional base of the dual-PiPER rig, written for
  r2rgen: chassis (about the size of an AgileX Ranger Mini, 0.74 x 0.50 x 0.34 m),
  a lift column whose carriage (lift_link) sits at (0.22448, 0, 1.1147) m from the
  base at lift 0 and travels -0.6 .. 0 m (public split-ALOHA description), a
  cross bar carrying the two arm plates at (0.144, +-0.306, 0.138) m from the
  carriage, and a head-camera arm fixed to the top of the column (camera at
  (0.30, 0, 1.30) m from the base; see rig.toml for why not on the carriage).
  Root frame mobile_base: on the floor under the chassis centre, x forward.
-->
<robot name="dual_piper_base">
  <material name="chassis"><color rgba="0.22 0.22 0.24 1"/></material>
  <material name="column"><color rgba="0.72 0.72 0.74 1"/></material>
  <link name="mobile_base">
    <visual>
      <origin xyz="0 0 0.17" rpy="0 0 0"/>
      <geometry><box size="0.74 0.50 0.34"/></geometry>
      <material name="chassis"/>
    </visual>
    <visual>
      <origin xyz="0.22448 0 0.90" rpy="0 0 0"/>
      <geometry><box size="0.08 0.08 1.12"/></geometry>
      <material name="column"/>
    </visual>
    <visual>
      <origin xyz="0.2472 0 1.34" rpy="0 0 0"/>
      <geometry><box size="0.045 0.03 0.03"/></geometry>
      <material name="column"/>
    </visual>
    <visual>
      <origin xyz="0.2795 0 1.31" rpy="0 0 0"/>
      <geometry><box size="0.04 0.12 0.04"/></geometry>
      <material name="chassis"/>
    </visual>
  </link>
  <link name="lift_link">
    <visual>
      <origin xyz="0.07 0 0.10" rpy="0 0 0"/>
      <geometry><box size="0.22 0.74 0.04"/></geometry>
      <material name="column"/>
    </visual>
  </link>
  <joint name="lift" type="prismatic">
    <parent link="mobile_base"/><child link="lift_link"/>
    <origin xyz="0.22448 0 1.1147" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.6" upper="0" effort="1000" velocity="0.05"/>
  </joint>
</robot>
