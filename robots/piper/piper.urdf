<?xml version="1.0"?>
<!--
  AgileX PiPER (6-DoF) with its parallel gripper, written for r2rgen from public
  numbers (see README "Robot descriptions" for the sources):
  - kinematics: joint origins, axes and limits of the current public
    piper_description chain (zero pose equals the SDK's zero pose, link6 at
    (0.0561, 0, 0.2132) m);
  - visual geometry: boxes and cylinders sized from the public meshes' bounding
    boxes (base 0.099x0.080x0.086, link2 a 0.097 tube 0.348 long, link3
    0.081x0.245x0.081, link5 0.060x0.115x0.061, gripper 0.145x0.071x0.067,
    fingers 0.056x0.077x0.025 m), placed along the segments between joints;
  - gripper: two prismatic fingers, 0-0.035 m each (0-0.07 m opening), the second
    mimicking the first.
  Frames: link6 = flange; tcp = 0.12 m along link6 z, between the finger pads.
-->
<robot name="piper">
  <material name="piper_black"><color rgba="0.12 0.12 0.13 1"/></material>
  <material name="piper_silver"><color rgba="0.78 0.78 0.80 1"/></material>
  <material name="finger"><color rgba="0.20 0.20 0.20 1"/></material>

  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.043" rpy="0 0 0"/>
      <geometry><box size="0.099 0.080 0.086"/></geometry>
      <material name="piper_black"/>
    </visual>
  </link>
  <link name="link1">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.037" length="0.073"/></geometry>
      <material name="piper_black"/>
    </visual>
  </link>
  <link name="link2">
    <visual>
      <origin xyz="0.1425 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.035" length="0.285"/></geometry>
      <material name="piper_silver"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0485" length="0.097"/></geometry>
      <material name="piper_black"/>
    </visual>
    <visual>
      <origin xyz="0.285 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0405" length="0.081"/></geometry>
      <material name="piper_black"/>
    </visual>
  </link>
  <link name="link3">
    <visual>
      <origin xyz="-0.011 -0.1254 0" rpy="1.5707963267948966 0 -0.0874"/>
      <geometry><cylinder radius="0.0315" length="0.22"/></geometry>
      <material name="piper_silver"/>
    </visual>
  </link>
  <link name="link4">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.063 0.063 0.065"/></geometry>
      <material name="piper_black"/>
    </visual>
  </link>
  <link name="link5">
    <visual>
      <origin xyz="0 -0.05 0" rpy="0 0 0"/>
      <geometry><box size="0.060 0.115 0.061"/></geometry>
      <material name="piper_black"/>
    </visual>
  </link>
  <link name="link6">
    <visual>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><box size="0.067 0.145 0.071"/></geometry>
      <material name="piper_black"/>
    </visual>
  </link>
  <link name="link7">
    <visual>
      <origin xyz="0 -0.028 0.0125" rpy="0 0 0"/>
      <geometry><box size="0.025 0.056 0.025"/></geometry>
      <material name="finger"/>
    </visual>
  </link>
  <link name="link8">
    <visual>
      <origin xyz="0 -0.028 0.0125" rpy="0 0 0"/>
      <geometry><box size="0.025 0.056 0.025"/></geometry>
      <material name="finger"/>
    </visual>
  </link>
  <link name="tcp"/>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.123" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="100" velocity="3.0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0" rpy="1.5708 -0.1359 -3.1416"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="3.14" effort="100" velocity="3.0"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0.28503 0 0" rpy="0 0 -1.7939"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="0" effort="100" velocity="3.0"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="-0.021984 -0.25075 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745" upper="1.745" effort="100" velocity="3.0"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/><child link="link5"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.22" upper="1.22" effort="100" velocity="3.0"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/><child link="link6"/>
    <origin xyz="8.8259e-05 -0.091 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="100" velocity="3.0"/>
  </joint>
  <joint name="joint7" type="prismatic">
    <parent link="link6"/><child link="link7"/>
    <origin xyz="0 0 0.1358" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.035" effort="10" velocity="0.1"/>
  </joint>
  <joint name="joint8" type="prismatic">
    <parent link="link6"/><child link="link8"/>
    <origin xyz="0 0 0.1358" rpy="1.5708 0 -3.1416"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.035" upper="0" effort="10" velocity="0.1"/>
    <mimic joint="joint7" multiplier="-1" offset="0"/>
  </joint>
  <joint name="link6-tcp" type="fixed">
    <parent link="link6"/><child link="tcp"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
  </joint>
</robot>
