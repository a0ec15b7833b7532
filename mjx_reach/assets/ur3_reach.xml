<!-- UR3 reach scene for MJX.
  Kinematics: standard DH of the UR3 (d1 0.1519, a2 -0.24365, a3 -0.21325, d4 0.11235, d5 0.08535,
  d6 0.0819, alpha [pi/2, 0, 0, pi/2, -pi/2, 0]). Body i is DH frame i-1 turned by joint i about its
  z axis; its child sits at (a_i, 0, d_i) turned by alpha_i about x, so the `flange` site is exactly
  the DH flange. Link geoms are offset along the joint axes by the URDF shoulder (0.1198) and elbow
  (0.0275) offsets. Primitive geoms only, no collisions (reaching needs none), so MJX does no
  contact work. The ball is a mocap body the env moves at every reset. -->
<mujoco model="ur3_reach">
  <compiler angle="radian" autolimits="true"/>
  <!-- Joint ranges are kept by the env's velocity command (a servoed arm stops at its limit), so
       limit constraints are off and MJX runs no constraint solver at all. -->
  <option timestep="0.01" integrator="implicitfast">
    <flag limit="disable"/>
  </option>

  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <global offwidth="640" offheight="640"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" condim="1" density="0"/>
    <joint type="hinge" axis="0 0 1" range="-6.28318531 6.28318531" damping="0.5" armature="0.05"/>
    <default class="arm">
      <geom type="capsule" rgba="0.62 0.66 0.72 1"/>
    </default>
    <default class="joint_cap">
      <geom type="capsule" rgba="0.22 0.36 0.62 1"/>
    </default>
    <default class="head">
      <geom type="box" rgba="0.95 0.75 0.1 1"/>
    </default>
  </default>

  <!-- mjx.ray (and some MJX paths) need at least one material. -->
  <asset>
    <material name="floor" rgba="0.35 0.38 0.35 1"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="0.6 0.8 2.5" dir="-0.25 -0.35 -1" diffuse="0.7 0.7 0.7"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="floor"/>
    <geom name="pedestal" type="box" size="0.075 0.075 0.02" pos="0 0 0.02" rgba="0.2 0.2 0.22 1"/>

    <camera name="front" pos="0.95 0 0.5" xyaxes="0 1 0 -0.3511 0 0.9363" fovy="58"/>

    <!-- Turned by pi about z (as UR's base vs base_link) so the zero pose reaches along +x. -->
    <body name="base" pos="0 0 0.04" quat="0 0 0 1">
      <body name="shoulder_link" gravcomp="1">
        <joint name="shoulder_pan"/>
        <inertial pos="0 0 0.07" mass="2.0" diaginertia="0.0060 0.0060 0.0032"/>
        <geom name="shoulder" class="joint_cap" fromto="0 0 0 0 0 0.1519" size="0.05"/>
        <body name="upper_arm_link" gravcomp="1" pos="0 0 0.1519" quat="0.7071067811865476 0.7071067811865476 0 0">
          <joint name="shoulder_lift"/>
          <inertial pos="-0.1218 0 0.1198" mass="3.42" diaginertia="0.0040 0.0190 0.0190"/>
          <geom name="shoulder_joint" class="joint_cap" fromto="0 0 0 0 0 0.1198" size="0.045"/>
          <geom name="upper_arm" class="arm" fromto="0 0 0.1198 -0.24365 0 0.1198" size="0.04"/>
          <body name="forearm_link" gravcomp="1" pos="-0.24365 0 0">
            <joint name="elbow" range="-3.14159265 3.14159265"/>
            <inertial pos="-0.1066 0 0.0923" mass="1.26" diaginertia="0.0010 0.0060 0.0060"/>
            <geom name="elbow_joint" class="joint_cap" fromto="0 0 0.0923 0 0 0.13" size="0.04"/>
            <geom name="forearm" class="arm" fromto="0 0 0.0923 -0.21325 0 0.0923" size="0.033"/>
            <body name="wrist_1_link" gravcomp="1" pos="-0.21325 0 0">
              <joint name="wrist_1"/>
              <inertial pos="0 0 0.1" mass="0.8" diaginertia="0.0008 0.0008 0.0005"/>
              <geom name="wrist_1" class="joint_cap" fromto="0 0 0.07 0 0 0.11235" size="0.032"/>
              <body name="wrist_2_link" gravcomp="1" pos="0 0 0.11235" quat="0.7071067811865476 0.7071067811865476 0 0">
                <joint name="wrist_2"/>
                <inertial pos="0 0 0.06" mass="0.8" diaginertia="0.0008 0.0008 0.0005"/>
                <geom name="wrist_2" class="joint_cap" fromto="0 0 0.03 0 0 0.08535" size="0.032"/>
                <body name="wrist_3_link" gravcomp="1" pos="0 0 0.08535" quat="0.7071067811865476 -0.7071067811865476 0 0">
                  <joint name="wrist_3"/>
                  <inertial pos="0 0 0.06" mass="0.35" diaginertia="0.0003 0.0003 0.0002"/>
                  <geom name="wrist_3" class="joint_cap" fromto="0 0 0.035 0 0 0.0819" size="0.03"/>
                  <site name="flange" pos="0 0 0.0819" size="0.005"/>
                  <!-- The head: a yellow gripper body with two fingers; `tip` is between the finger ends. -->
                  <geom name="head" class="head" pos="0 0 0.097" size="0.035 0.02 0.015"/>
                  <geom name="finger_left" class="head" pos="0 0.014 0.132" size="0.008 0.006 0.02"/>
                  <geom name="finger_right" class="head" pos="0 -0.014 0.132" size="0.008 0.006 0.02"/>
                  <site name="tip" pos="0 0 0.152" size="0.005"/>
                  <camera name="wrist" pos="0 0.045 0.09" quat="0 1 0 0" fovy="75"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="target" mocap="true" pos="0.3 0.1 0.2">
      <geom name="ball" type="sphere" size="0.025" rgba="0.9 0.05 0.05 1"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="shoulder_pan" joint="shoulder_pan" kv="50" ctrlrange="-3.14159265 3.14159265"/>
    <velocity name="shoulder_lift" joint="shoulder_lift" kv="50" ctrlrange="-3.14159265 3.14159265"/>
    <velocity name="elbow" joint="elbow" kv="50" ctrlrange="-3.14159265 3.14159265"/>
    <velocity name="wrist_1" joint="wrist_1" kv="20" ctrlrange="-6.28318531 6.28318531"/>
    <velocity name="wrist_2" joint="wrist_2" kv="20" ctrlrange="-6.28318531 6.28318531"/>
    <velocity name="wrist_3" joint="wrist_3" kv="20" ctrlrange="-6.28318531 6.28318531"/>
  </actuator>
</mujoco>
