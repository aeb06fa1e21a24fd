<!--
  Point Maze: a point mass in the U-maze of Ant Maze (envs_mjx/maze.py, MAZE_LAYOUT,
  8 m cells, the same world frame: the start cell r at (0, 0), the corridor
  (0,0) -> (16,0) -> (16,16) -> (0,16), free space x, y in [-4, 20]); built for CPU speed.

  Point: a 0.5 m sphere of 1 kg on two slide joints (x, y), so qpos is its world xy.
  It has no z freedom and gravity is off: no floor, no floor contact. It floats at
  z = 2, half the walls' height, so that however deep it sinks sideways into the
  inner wall box (at most 0.25 m) the box's nearest face stays a side, never the
  bottom (at z = 0.5 a sphere 1 m deep would be pushed along z, which it cannot move). Each joint has a
  velocity servo (kv 40: force = 40 (ctrl - qvel) N), so ctrl is the commanded
  velocity in m/s; envs_mjx/pointmaze.py sends ctrl = action_scale * action.

  Walls: the same five boxes as assets/antmaze.xml (what a renderer draws). Collision:
  the four outer walls as half-spaces (the invisible planes face_*, on the boxes' inner
  faces, normals inward) and the inner wall box: 5 explicit sphere-plane / sphere-box
  pairs, nothing else (every geom has contype = conaffinity = 0).

  Speed settings, chosen deliberately:
  - 25 ms physics step, 4 substeps per control step (0.1 s control period, as Ant
    Maze's): at the default action_scale of 10 m/s the point moves at most 1 m per
    control step, 0.25 m per physics step (a wall is 8 m thick, nothing tunnels).
    A 50 ms step (2 substeps) was tried: arriving at full speed the sphere could
    sink 0.5 m, its whole radius, into a wall before the contact pushed it out.
  - Euler integrator, kv = mass / timestep: in free space the velocity equals the
    command after one physics step (v' = v + dt kv (u - v) / m = u), a deadbeat servo.
    implicitfast with kv 100 was tried and rejected: against a wall the implicit servo
    and the soft contact fought, the sphere sank 0.96 m into a wall plane and passed
    through the inner wall box (its nearest face became the box's bottom).
  - Newton solver, 2 iterations, 4 line-search iterations: at most two walls touch.
  - Contacts as stiff as MuJoCo allows at this step (time constant 2 x 25 ms,
    impedance 0.99): held against a wall by the servo's full push (400 N on 1 kg) the
    sphere rests about 0.01 m deep. A contact acts from the first physics step that
    finds the sphere inside, so arriving at full speed it may first sink up to one
    step's travel (0.25 m) before it is pushed out;
    tests/test_pointmaze.py bounds both.
-->
<mujoco model="pointmaze">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.025" iterations="2" ls_iterations="4" solver="Newton" integrator="Euler" gravity="0 0 0">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.8 0.6 0.4 1"/>
    <!-- the contact pairs' own parameters (a pair does not take its geoms'): frictionless -->
    <pair condim="1" solref="0.05 1" solimp="0.99 0.99 0.001"/>
    <default class="wall">
      <geom type="box" rgba="0.4 0.4 0.4 1"/>
    </default>
    <default class="face">
      <geom type="plane" size="12 2 0.1" rgba="0.4 0.4 0.4 0" group="3"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="12 12"/>
  </asset>

  <worldbody>
    <light pos="8 8 40" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="8 8 38" xyaxes="1 0 0 0 1 0"/>
    <geom name="floor" type="plane" size="20 20 0.1" pos="8 8 0" material="floor"/>

    <!-- walls (drawn): five boxes covering the 18 wall cells of the layout -->
    <geom name="wall_south" class="wall" pos="8 -8 2" size="20 4 2"/>
    <geom name="wall_north" class="wall" pos="8 24 2" size="20 4 2"/>
    <geom name="wall_west" class="wall" pos="-8 8 2" size="4 12 2"/>
    <geom name="wall_east" class="wall" pos="24 8 2" size="4 12 2"/>
    <geom name="wall_inner" class="wall" pos="4 8 2" size="8 4 2"/>
    <!-- walls (collided): the outer walls' inner faces as half-spaces, normals inward -->
    <geom name="face_south" class="face" pos="8 -4 2" zaxis="0 1 0"/>
    <geom name="face_north" class="face" pos="8 20 2" zaxis="0 -1 0"/>
    <geom name="face_west" class="face" pos="-4 8 2" zaxis="1 0 0" size="2 12 0.1"/>
    <geom name="face_east" class="face" pos="20 8 2" zaxis="-1 0 0" size="2 12 0.1"/>

    <!-- the goal marker (visual only: a renderer may move it; radius = success threshold) -->
    <site name="goal" pos="0 16 0.01" size="2 0.01" type="cylinder" rgba="0.1 0.8 0.1 0.3"/>

    <body name="point" pos="0 0 2">
      <joint name="x" type="slide" axis="1 0 0" limited="false"/>
      <joint name="y" type="slide" axis="0 1 0" limited="false"/>
      <geom name="point" type="sphere" size="0.5" mass="1" rgba="0.9 0.3 0.2 1"/>
    </body>
  </worldbody>

  <contact>
    <pair geom1="face_south" geom2="point"/>
    <pair geom1="face_north" geom2="point"/>
    <pair geom1="face_west" geom2="point"/>
    <pair geom1="face_east" geom2="point"/>
    <pair geom1="wall_inner" geom2="point"/>
  </contact>

  <actuator>
    <velocity name="x" joint="x" kv="40" ctrlrange="-10 10"/>
    <velocity name="y" joint="y" kv="40" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
