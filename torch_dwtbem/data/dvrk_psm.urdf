<?xml version="1.0"?>
<!--
  dVRK patient-side manipulator (PSM) with the large needle driver, as a serial chain.
  Written by the torch_dwtbem project from the modified-DH table published in
  jhu-dvrk/sawIntuitiveResearchKit (share/kinematic/PSM.json and
  share/tool/LARGE_NEEDLE_DRIVER_400006.json); see robots/README.md for every number.

  Conversion (modified DH, Craig): i-1_T_i = Rx(alpha) Tx(a) Rz(theta) Tz(d).
  Each DH joint is one moving URDF joint followed by one fixed joint:
    moving  psm_<name>         origin xyz=(a 0 0) rpy=(alpha 0 0), axis z
    fixed   psm_<name>_offset  origin xyz=(0 0 d) rpy=(0 0 theta_offset)   (revolute)
                               origin xyz=(0 0 d_offset) rpy=(0 0 theta)   (prismatic)
  Tx(a) commutes with Rx(alpha), and Rz(q) commutes with Rz(offset) Tz(d), so the product
  equals the DH transform exactly, and no rotation ever needs a general rpy conversion
  (no gimbal lock). The link after psm_<name>_offset is DH frame i (psm_link<i>).
  The parallelogram is not modelled (no mimic joints); the jaw is a side branch.
  Velocity limits are the project's choice (not from the dVRK files).
-->
<robot name="dvrk_psm">
  <link name="psm_base"/>
  <link name="psm_yaw_moving"/>
  <link name="psm_link1"/>
  <link name="psm_pitch_moving"/>
  <link name="psm_link2"/>
  <link name="psm_insertion_moving"/>
  <link name="psm_link3"/>
  <link name="psm_roll_moving"/>
  <link name="psm_link4"/>
  <link name="psm_wrist_pitch_moving"/>
  <link name="psm_link5"/>
  <link name="psm_wrist_yaw_moving"/>
  <link name="psm_link6"/>
  <link name="psm_tool_tip"/>
  <link name="psm_jaw_link"/>

  <!-- 1 yaw: R, alpha=+1.5708, a=0, d=0, offset=+1.5708 -->
  <joint name="psm_yaw" type="revolute">
    <parent link="psm_base"/>
    <child link="psm_yaw_moving"/>
    <origin xyz="0 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.588" upper="1.588" effort="3.316" velocity="1.5"/>
  </joint>
  <joint name="psm_yaw_offset" type="fixed">
    <parent link="psm_yaw_moving"/>
    <child link="psm_link1"/>
    <origin xyz="0 0 0" rpy="0 0 1.5708"/>
  </joint>

  <!-- 2 pitch: R, alpha=-1.5708, a=0, d=0, offset=-1.5708 -->
  <joint name="psm_pitch" type="revolute">
    <parent link="psm_link1"/>
    <child link="psm_pitch_moving"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.925025" upper="0.925025" effort="3.316" velocity="1.5"/>
  </joint>
  <joint name="psm_pitch_offset" type="fixed">
    <parent link="psm_pitch_moving"/>
    <child link="psm_link2"/>
    <origin xyz="0 0 0" rpy="0 0 -1.5708"/>
  </joint>

  <!-- 3 insertion: P, alpha=+1.5708, a=0, theta=0, offset=-0.4318 -->
  <joint name="psm_insertion" type="prismatic">
    <parent link="psm_link2"/>
    <child link="psm_insertion_moving"/>
    <origin xyz="0 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.24" effort="9.878" velocity="0.2"/>
  </joint>
  <joint name="psm_insertion_offset" type="fixed">
    <parent link="psm_insertion_moving"/>
    <child link="psm_link3"/>
    <origin xyz="0 0 -0.4318" rpy="0 0 0"/>
  </joint>

  <!-- 4 roll: R, alpha=0, a=0, d=0.4162, offset=0 -->
  <joint name="psm_roll" type="revolute">
    <parent link="psm_link3"/>
    <child link="psm_roll_moving"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.53786" upper="4.53786" effort="0.33" velocity="3.0"/>
  </joint>
  <joint name="psm_roll_offset" type="fixed">
    <parent link="psm_roll_moving"/>
    <child link="psm_link4"/>
    <origin xyz="0 0 0.4162" rpy="0 0 0"/>
  </joint>

  <!-- 5 wrist_pitch: R, alpha=-1.5708, a=0, d=0, offset=-1.5708 -->
  <joint name="psm_wrist_pitch" type="revolute">
    <parent link="psm_link4"/>
    <child link="psm_wrist_pitch_moving"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.39626" upper="1.39626" effort="0.25" velocity="3.0"/>
  </joint>
  <joint name="psm_wrist_pitch_offset" type="fixed">
    <parent link="psm_wrist_pitch_moving"/>
    <child link="psm_link5"/>
    <origin xyz="0 0 0" rpy="0 0 -1.5708"/>
  </joint>

  <!-- 6 wrist_yaw: R, alpha=-1.5708, a=0.0091, d=0, offset=-1.5708 -->
  <joint name="psm_wrist_yaw" type="revolute">
    <parent link="psm_link5"/>
    <child link="psm_wrist_yaw_moving"/>
    <origin xyz="0.0091 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.39626" upper="1.39626" effort="0.20" velocity="3.0"/>
  </joint>
  <joint name="psm_wrist_yaw_offset" type="fixed">
    <parent link="psm_wrist_yaw_moving"/>
    <child link="psm_link6"/>
    <origin xyz="0 0 0" rpy="0 0 -1.5708"/>
  </joint>

  <!-- tooltip offset, rotation only: [[0,-1,0],[0,0,1],[-1,0,0]] = Rz(0) Ry(pi/2) Rx(-pi/2);
       the tool file gives an exact integer matrix, so pi/2 is written to full float64 digits -->
  <joint name="psm_tool_tip_fixed" type="fixed">
    <parent link="psm_link6"/>
    <child link="psm_tool_tip"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 1.5707963267948966 0"/>
  </joint>

  <!-- jaw: a side branch on DH frame 6 about the wrist-yaw axis, not on the path to the tip -->
  <joint name="psm_jaw" type="revolute">
    <parent link="psm_link6"/>
    <child link="psm_jaw_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.698132" upper="1.39626" effort="0.16" velocity="3.0"/>
  </joint>
</robot>
