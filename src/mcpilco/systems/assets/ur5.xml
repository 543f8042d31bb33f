<!--
  6-joint arm with the kinematic and inertial parameters of a UR5 (written for this project).

  Kinematics: the public Denavit-Hartenberg parameters of the UR5
    d1 = 0.089159, a2 = -0.425, a3 = -0.39225, d4 = 0.10915, d5 = 0.09465, d6 = 0.0823 (m),
    alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
  Every body frame is placed at the origin of DH frame i for q = 0 with world orientation;
  joint i sits at the origin of DH frame i-1 with axis z_{i-1}, so forward kinematics equals
  the DH chain (tests/test_mujoco.py checks the flange position against it).
  Inertia: the public link masses (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879 kg) and centres of
  mass (given in DH frame i, rotated here into the body frame). The rotational inertias are not
  public: each link is approximated by a solid cylinder (radius and length in the comments).
  Drives: torque motors (ctrl = joint torque in N m; bounds applied by the Python plant),
  reflected rotor inertia (armature) and viscous joint friction as for geared joints.
  Physics step 2 ms; the plant holds each torque for a 0.02 s control period (10 sub-steps).
-->
<mujoco model="mcpilco_ur5">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" rgba=".7 .7 .75 1"/>
    <joint type="hinge" limited="false" damping="1.0"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".92 .92 .92" rgb2=".8 .8 .8"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0 -1.5 2.5" dir="0 0.5 -1"/>
    <camera name="front" pos="-0.3 -2.4 0.9" xyaxes="1 0 0 0 0.35 1"/>
    <geom name="floor" type="plane" pos="0 0 -0.05" size="3 3 0.1" material="grid"/>
    <geom name="base" type="cylinder" pos="0 0 0.02" size="0.075 0.04" rgba=".3 .3 .35 1"/>
    <!-- link 1 (shoulder): cylinder r 0.06, l 0.15 about the joint-2 axis -->
    <body name="link1" pos="0 0 0.089159">
      <joint name="shoulder_pan" pos="0 0 -0.089159" axis="0 0 1" armature="0.5"/>
      <inertial pos="0 -0.00193 -0.02561" mass="3.7" diaginertia="0.010268 0.00666 0.010268"/>
      <geom type="cylinder" fromto="0 0 -0.07 0 0 0" size="0.06"/>
      <geom type="cylinder" fromto="0 0.07 0 0 -0.07 0" size="0.06" rgba=".2 .45 .8 1"/>
      <!-- link 2 (upper arm): cylinder r 0.054, l 0.425 along x -->
      <body name="link2" pos="-0.425 0 0">
        <joint name="shoulder_lift" pos="0.425 0 0" axis="0 -1 0" armature="0.5"/>
        <inertial pos="0.2125 -0.11336 0" mass="8.393" diaginertia="0.012237 0.132452 0.132452"/>
        <geom type="capsule" fromto="0.425 -0.12 0 0 -0.12 0" size="0.054"/>
        <geom type="cylinder" fromto="0 0 0 0 -0.16 0" size="0.055" rgba=".2 .45 .8 1"/>
        <!-- link 3 (forearm): cylinder r 0.04, l 0.39225 along x -->
        <body name="link3" pos="-0.39225 0 0">
          <joint name="elbow" pos="0.39225 0 0" axis="0 -1 0" armature="0.3"/>
          <inertial pos="0.15 -0.0265 0" mass="2.275" diaginertia="0.00182 0.030079 0.030079"/>
          <geom type="capsule" fromto="0.39225 -0.03 0 0 -0.03 0" size="0.04"/>
          <!-- link 4 (wrist 1): cylinder r 0.045, l 0.12 along y -->
          <body name="link4" pos="0 -0.10915 0">
            <joint name="wrist_1" pos="0 0.10915 0" axis="0 -1 0" armature="0.1"/>
            <inertial pos="0 0.0018 -0.01634" mass="1.219"
                      diaginertia="0.00208 0.001234 0.00208"/>
            <geom type="cylinder" fromto="0 0.1 0 0 -0.03 0" size="0.045" rgba=".2 .45 .8 1"/>
            <!-- link 5 (wrist 2): cylinder r 0.045, l 0.12 along z -->
            <body name="link5" pos="0 0 -0.09465">
              <joint name="wrist_2" pos="0 0 0.09465" axis="0 0 -1" armature="0.1"/>
              <inertial pos="0 -0.01634 0.0018" mass="1.219"
                        diaginertia="0.00208 0.00208 0.001234"/>
              <geom type="cylinder" fromto="0 0 0.08 0 0 -0.03" size="0.045"/>
              <!-- link 6 (wrist 3): cylinder r 0.045, l 0.0305 along y -->
              <body name="link6" pos="0 -0.0823 0">
                <joint name="wrist_3" pos="0 0.0823 0" axis="0 -1 0" armature="0.1"/>
                <inertial pos="0 0.001159 0" mass="0.1879"
                          diaginertia="0.00011 0.00019 0.00011"/>
                <geom type="cylinder" fromto="0 0.06 0 0 0 0" size="0.04"
                      rgba=".2 .45 .8 1"/>
                <site name="flange" pos="0 0 0" size="0.015" rgba=".8 .1 .1 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" ctrllimited="false"/>
    <motor name="shoulder_lift" joint="shoulder_lift" ctrllimited="false"/>
    <motor name="elbow" joint="elbow" ctrllimited="false"/>
    <motor name="wrist_1" joint="wrist_1" ctrllimited="false"/>
    <motor name="wrist_2" joint="wrist_2" ctrllimited="false"/>
    <motor name="wrist_3" joint="wrist_3" ctrllimited="false"/>
  </actuator>
</mujoco>
