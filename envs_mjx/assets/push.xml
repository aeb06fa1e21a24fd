<!--
  Sawyer-style planar pushing (PAIR paper, Appendix B.1.1), built for MJX speed.

  World frame: the table top is the plane z = 0, centred at the origin, 0.6 m x 0.6 m.
  The hand and the puck each move in the plane through two slide joints, so their
  qpos are their world xy positions. The hand is driven by velocity servos (the
  policy's relative movement, see envs_mjx/push.py); the puck has no actuator and
  moves only when the hand touches it (one explicit contact pair).

  Speed settings, chosen deliberately:
  - every geom has contype = conaffinity = 0; the only collision is the explicit
    hand-puck <pair>, frictionless (condim 1): two spheres at the same height, the
    cheapest collider MJX has. The puck's sliding friction on the table is joint
    damping, so there is no puck-table contact to solve.
  - Newton solver with 2 iterations and 4 line-search iterations: one contact and
    four joint limits converge in one or two.
  - implicitfast integrator (the velocity servo's damping is integrated implicitly,
    so kv can be large at a 10 ms step); eulerdamp disabled (it only affects Euler).
  - 10 ms physics step, 5 substeps per control step (20 Hz control).
-->
<mujoco model="push">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" iterations="2" ls_iterations="4" solver="Newton" integrator="implicitfast" gravity="0 0 0">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0"/>
    <joint limited="true"/>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".55 .45 .35" rgb2=".5 .4 .3" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
  </asset>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="0 -0.55 0.75" xyaxes="1 0 0 0 0.8 0.6"/>
    <geom name="table" type="box" size="0.3 0.3 0.01" pos="0 0 -0.01" material="table"/>
    <!-- the goal marker (visual only); envs_mjx.push moves it for rendering -->
    <site name="goal" pos="0 0 0.001" size="0.05 0.001" type="cylinder" rgba="0.1 0.8 0.1 0.4"/>

    <body name="hand" pos="0 0 0.03">
      <joint name="hand_x" type="slide" axis="1 0 0" range="-0.28 0.28"/>
      <joint name="hand_y" type="slide" axis="0 1 0" range="-0.28 0.28"/>
      <geom name="hand" type="sphere" size="0.02" mass="1" rgba="0.2 0.3 0.9 1"/>
    </body>

    <body name="puck" pos="0 0 0.03">
      <joint name="puck_x" type="slide" axis="1 0 0" range="-0.27 0.27" damping="1.0"/>
      <joint name="puck_y" type="slide" axis="0 1 0" range="-0.27 0.27" damping="1.0"/>
      <geom name="puck" type="sphere" size="0.03" mass="0.2" rgba="0.9 0.3 0.2 1"/>
    </body>
  </worldbody>

  <contact>
    <pair geom1="hand" geom2="puck" condim="1"/>
  </contact>

  <actuator>
    <velocity name="hand_x" joint="hand_x" kv="40" ctrlrange="-1 1"/>
    <velocity name="hand_y" joint="hand_y" kv="40" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
