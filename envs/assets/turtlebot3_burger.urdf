<?xml version="1.0"?>
<!--
  TurtleBot3 Burger for tb3nav's PyBullet backend, written for this project from the robot facts in
  assets/stages.json "robot" (tb3nav.envs.stages.robot_facts()). Those facts were read off
    ROBOTIS-GIT/turtlebot3_simulations@humble-devel turtlebot3_gazebo/models/turtlebot3_burger/model.sdf and
    turtlebot3_gazebo/urdf/turtlebot3_burger.urdf
  (collision geometry, joint origins and link masses; no mesh is used, the visuals are the collision shapes).

  Frames (all lengths in metres):
  - base_footprint (root): on the ground under the wheel-axle centre; this is the pose /odom reports and the pose
    the simulator reads and writes. It carries a negligible mass so PyBullet treats the base as free (a root with
    mass 0 would be fixed to the world) and its inertial frame coincides with the link frame, so
    get/resetBasePositionAndOrientation speak about base_footprint itself.
  - base_link: 0.010 above base_footprint ("the model origin rests 0.010 m above the ground", stages.json).
    Consistency check: wheel axle at z 0.023 in base_link = 0.033 above ground = the wheel radius, so the wheels
    touch the ground exactly when base_footprint is at z = 0.
  - base_scan: the LIDAR scan origin, (-0.032, 0, 0.171) in base_link = 0.181 m above ground.

  Inertia tensors are those of uniform solids of the collision shapes with the listed masses (box: m/12 (b²+c²),
  cylinder: m/12 (3r²+h²) across and m r²/2 along the axis, sphere: 2/5 m r²); the source files list only masses
  that we trust. The base's centre of mass is put at the centre of its collision box, 0.032 m behind the axle, so the
  robot rests on its rear caster as the real Burger does.
-->
<robot name="turtlebot3_burger">

  <link name="base_footprint">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/>
    </inertial>
  </link>

  <joint name="base_joint" type="fixed">
    <parent link="base_footprint"/>
    <child link="base_link"/>
    <!-- model origin 0.010 m above the ground (stages.json robot.frame_note) -->
    <origin xyz="0 0 0.010" rpy="0 0 0"/>
  </joint>

  <link name="base_link">
    <!-- collision box 0.140 x 0.140 x 0.143 centred at (-0.032, 0, 0.070) (turtlebot3_burger.urdf;
         model.sdf has 0.140 high); mass 0.8257 kg (stages.json robot.mass_kg.base) -->
    <inertial>
      <origin xyz="-0.032 0 0.070" rpy="0 0 0"/>
      <mass value="0.8257"/>
      <inertia ixx="2.7557e-03" ixy="0" ixz="0" iyy="2.7557e-03" iyz="0" izz="2.6973e-03"/>
    </inertial>
    <visual>
      <origin xyz="-0.032 0 0.070" rpy="0 0 0"/>
      <geometry><box size="0.140 0.140 0.143"/></geometry>
    </visual>
    <collision>
      <origin xyz="-0.032 0 0.070" rpy="0 0 0"/>
      <geometry><box size="0.140 0.140 0.143"/></geometry>
    </collision>
  </link>

  <!-- wheels: radius 0.033, width 0.018, axle at (0, +/-0.080, 0.023) in base_link (separation 0.160);
       the roll of -pi/2 turns the cylinder's axis (local z) onto +y, so a positive joint velocity drives forward.
       mass 0.0285 kg each (stages.json robot.mass_kg.wheel_each) -->
  <joint name="wheel_left_joint" type="continuous">
    <parent link="base_link"/>
    <child link="wheel_left_link"/>
    <origin xyz="0.0 0.080 0.023" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>

  <link name="wheel_left_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.0285"/>
      <inertia ixx="8.528e-06" ixy="0" ixz="0" iyy="8.528e-06" iyz="0" izz="1.5519e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder length="0.018" radius="0.033"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder length="0.018" radius="0.033"/></geometry>
    </collision>
  </link>

  <joint name="wheel_right_joint" type="continuous">
    <parent link="base_link"/>
    <child link="wheel_right_link"/>
    <origin xyz="0.0 -0.080 0.023" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>

  <link name="wheel_right_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.0285"/>
      <inertia ixx="8.528e-06" ixy="0" ixz="0" iyy="8.528e-06" iyz="0" izz="1.5519e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder length="0.018" radius="0.033"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder length="0.018" radius="0.033"/></geometry>
    </collision>
  </link>

  <!-- rear caster: a sphere of radius 0.005 at (-0.081, 0, -0.004) in base_link (stages.json robot.caster), i.e.
       the data puts its lowest point 1 mm above the ground; we lower it by that 1 mm (z -0.005) so that the robot,
       whose centre of mass is behind the axle, rests level on wheels and caster at z = 0 instead of rocking back
       at every reset.
       mass 0.005 kg (stages.json robot.mass_kg.caster); its friction is set to zero by the simulator. -->
  <joint name="caster_back_joint" type="fixed">
    <parent link="base_link"/>
    <child link="caster_back_link"/>
    <origin xyz="-0.081 0 -0.005" rpy="0 0 0"/>
  </joint>

  <link name="caster_back_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="5e-08" ixy="0" ixz="0" iyy="5e-08" iyz="0" izz="5e-08"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.005"/></geometry>
    </collision>
  </link>

  <!-- LIDAR (LDS-01): scan origin at (-0.032, 0, 0.171) in base_link = 0.181 m above ground (stages.json
       robot.lidar.mount_offset / scan_height_above_ground); its housing is a cylinder r 0.0508, h 0.055 centred at
       (-0.020, 0, 0.161) in base_link (stages.json robot.lidar_body), i.e. (0.012, 0, -0.010) from the scan origin.
       mass 0.114 kg (stages.json robot.mass_kg.lidar). -->
  <joint name="scan_joint" type="fixed">
    <parent link="base_link"/>
    <child link="base_scan"/>
    <origin xyz="-0.032 0 0.171" rpy="0 0 0"/>
  </joint>

  <link name="base_scan">
    <inertial>
      <origin xyz="0.012 0 -0.010" rpy="0 0 0"/>
      <mass value="0.114"/>
      <inertia ixx="1.0229e-04" ixy="0" ixz="0" iyy="1.0229e-04" iyz="0" izz="1.4710e-04"/>
    </inertial>
    <visual>
      <origin xyz="0.012 0 -0.010" rpy="0 0 0"/>
      <geometry><cylinder length="0.055" radius="0.0508"/></geometry>
    </visual>
    <collision>
      <origin xyz="0.012 0 -0.010" rpy="0 0 0"/>
      <geometry><cylinder length="0.055" radius="0.0508"/></geometry>
    </collision>
  </link>

</robot>
