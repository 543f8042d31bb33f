<!--
  Cart-pole for mcpilco (written for this project).

  A cart (0.5 kg) slides on a rail along x, with viscous friction 0.1 N s/m; a uniform rod
  (0.5 kg, 0.5 m) hangs from a hinge on the cart. theta = 0 hangs down and theta = pi is
  upright; the hinge axis is -y so that the tip is at x = p + l sin(theta), as in
  mcpilco.systems.cartpole. One motor pushes the cart with force = ctrl (N); the bound is
  applied by the Python plant. The physics step is 5 ms (RK4); the plant holds each input for
  a 0.05 s control period (10 sub-steps).
-->
<mujoco model="mcpilco_cartpole">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.005" integrator="RK4" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".92 .92 .92" rgb2=".8 .8 .8"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 -2 3" dir="0 0.5 -1"/>
    <camera name="side" pos="0 -3.2 0.1" xyaxes="1 0 0 0 0 1"/>
    <geom name="floor" type="plane" pos="0 0 -0.8" size="6 2 0.1" material="grid"
          contype="0" conaffinity="0"/>
    <geom name="rail" type="capsule" fromto="-5 0 0 5 0 0" size="0.012" rgba=".4 .4 .4 1"
          contype="0" conaffinity="0"/>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1" limited="false"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      <geom name="cart" type="box" size="0.15 0.08 0.05" rgba=".2 .4 .8 1"
            contype="0" conaffinity="0"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 -1 0" damping="0" limited="false"/>
        <!-- uniform rod: centre of mass at l/2, inertia m l^2 / 12 about the centre -->
        <inertial pos="0 0 -0.25" mass="0.5" diaginertia="0.0104166667 0.0104166667 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" rgba=".9 .5 .1 1"
              contype="0" conaffinity="0"/>
        <site name="tip" pos="0 0 -0.5" size="0.03" rgba=".8 .1 .1 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="1" ctrllimited="false"/>
  </actuator>
</mujoco>
