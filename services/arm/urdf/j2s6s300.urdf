<?xml version="1.0"?>
<!--
  Kinova Gen2 6-DOF, spherical wrist (j2s6s300): kinematic chain only.

  Joint origins are the public kinova-ros description (shared/FACTS.md, "Kinova Gen2 6-DOF").
  Each joint turns about its child frame's +z:
      child = parent * Trans(xyz) * Rz(yaw) Ry(pitch) Rx(roll) * Rz(q)
  which is exactly URDF's <origin rpy="roll pitch yaw"> convention.

  Joints 1, 4 and 6 turn without end on the real arm; they are revolute here with
  software limits of +-4 pi (two turns each way) so that the joint vector stays a plain
  6-vector. Speeds are the arm's maxima (36 deg/s large, 48 deg/s small), in rad/s.
  No inertial or geometry data: only kinematics is used. The cutter and camera frames
  are added at run time (leafbot.services.arm.kinematics.ArmModel), not here.
-->
<robot name="j2s6s300">
  <link name="base_link"/>

  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0.15675" rpy="0 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-12.566370614359172" upper="12.566370614359172" velocity="0.6283185307179586" effort="40"/>
  </joint>
  <link name="link_1"/>

  <!-- 47..313 deg -->
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0.0016 -0.11875" rpy="-1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.8203047484373349" upper="5.462880558742251" velocity="0.6283185307179586" effort="80"/>
  </joint>
  <link name="link_2"/>

  <!-- 19..341 deg -->
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0 -0.410 0" rpy="0 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.33161255787892263" upper="5.951572749300664" velocity="0.6283185307179586" effort="40"/>
  </joint>
  <link name="link_3"/>

  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0 0.2073 -0.0114" rpy="-1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-12.566370614359172" upper="12.566370614359172" velocity="0.8377580409572781" effort="20"/>
  </joint>
  <link name="link_4"/>

  <!-- 30..330 deg -->
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 -0.10375" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.5235987755982988" upper="5.759586531581287" velocity="0.8377580409572781" effort="20"/>
  </joint>
  <link name="link_5"/>

  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0.10375 0" rpy="-1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-12.566370614359172" upper="12.566370614359172" velocity="0.8377580409572781" effort="20"/>
  </joint>
  <link name="link_6"/>

  <!-- Kinova's tool frame (the end effector of kinova-ros). -->
  <joint name="tool_joint" type="fixed">
    <parent link="link_6"/>
    <child link="tool"/>
    <origin xyz="0 0 -0.1600" rpy="3.141592653589793 0 1.5707963267948966"/>
  </joint>
  <link name="tool"/>
</robot>
