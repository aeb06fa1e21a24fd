<!--
  Ant Maze (PAIR paper, Appendix B.1.2): the U-shaped maze of Nachum et al. (2018),
  built for MJX speed.

  Maze: 8 m cells; layout (envs_mjx/maze.py, MAZE_LAYOUT), row i / column j:
      1 1 1 1 1        row 0   y = -8
      1 r 0 0 1        row 1   y =  0
      1 1 1 0 1        row 2   y =  8
      1 0 0 0 1        row 3   y = 16
      1 1 1 1 1        row 4   y = 24
  Cell (i, j) is centred at world (8 (j - 1), 8 (i - 1)), as in Nachum's maze_env.py
  (row index grows with y), so the start cell r sits at (0, 0) and the free corridor
  runs (0,0) -> (16,0) -> (16,16) -> (0,16); the free space is x, y in [-4, 20]
  (24 m x 24 m).

  Ant: brax's / gym's ant (capsule legs, sphere torso, free joint, two hinges per
  leg, armature 1, damping 1, density 5), with a sphere at each foot. Motors have
  gear 1 and ctrlrange [-30, 30] as in Nachum's ant.xml, so ctrl is the joint torque
  in N m; envs_mjx/antmaze.py sends ctrl = 30 * action for actions in [-1, 1] (the
  paper's policy output clipped to [-30, 30] is our action times 30). Actuator order
  follows brax: hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3.

  Walls: the five boxes (south and north rows, west and east columns, the inner
  wall; 4 m tall) cover the 18 wall cells exactly and are what a renderer draws.
  Collision uses the same walls more cheaply: the free space lies inside the square
  [-4, 20]^2, so the four outer walls act exactly as four half-spaces (the invisible
  planes face_*, on the boxes' inner faces, normals inward), and only the inner wall
  needs a box.

  Speed settings, chosen deliberately (CPU, batch 64, random torques, control steps
  per second: no wall contact at all 12.6k; walls as five boxes 5.0k; outer walls
  as planes 5.6k; planes and the contact cap below 7.2k):
  - every geom has contype = conaffinity = 0; collisions are the explicit <pair>s
    only, 30 of them: floor vs torso and the four feet (sphere-plane), and torso and
    feet vs the four outer faces (sphere-plane, the cheapest MJX collider) and the
    inner box (sphere-box). No self-collision (as in brax's ant). The legs between
    hip and foot do not touch the walls: a knee may graze into a wall in odd poses,
    but the torso and the feet, the ant's extreme points, cannot, and the walls are
    8 m thick, so nothing crosses them.
  - max_contact_points 12: MJX keeps only the 12 deepest of the 30 contacts for the
    solver (a torso and four feet touch at most two walls and the floor; the tests
    check that no touching contact is ever dropped). max_geom_pairs is not used: it
    ranks pairs by bounding-sphere distance, which for long wall boxes (radius up to
    20 m) prefers far walls to near ones, and the 5 sphere-box pairs left are cheap.
  - Newton solver, 1 iteration, 4 line-search iterations, Euler integrator with
    eulerdamp disabled: brax's MJX ant settings. implicitfast is not used: with one
    Newton iteration it blew the ant up within seconds under random torques (in MJX
    and in MuJoCo alike), and it needs 2-4 iterations to be stable, which is slower.
  - 20 ms physics step, 5 substeps per control step: a 0.1 s control period, that of
    Nachum's ant (timestep 0.02, frame_skip 5), so a 500-step episode is 50 s of
    simulated time, at the cost of brax's 10 ms x 5. Contacts are as soft as MuJoCo
    allows at this step (time constant 2 x 20 ms): an ant thrown at a wall at 5 m/s
    sinks about 0.1 m into it before it is pushed back.
-->
<mujoco model="antmaze">
  <compiler angle="degree" autolimits="true" inertiafromgeom="true"/>
  <option timestep="0.02" iterations="1" ls_iterations="4" solver="Newton" integrator="Euler">
    <flag eulerdamp="disable"/>
  </option>

  <custom>
    <!-- MJX: keep the 12 deepest of the 30 candidate contacts (see the header) -->
    <numeric name="max_contact_points" data="12"/>
  </custom>

  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom contype="0" conaffinity="0" condim="3" density="5.0" friction="1 0.5 0.5" rgba="0.8 0.6 0.4 1"/>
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

    <body name="torso" pos="0 0 0.75">
      <joint name="root" type="free" armature="0" damping="0" limited="false"/>
      <geom name="torso" type="sphere" size="0.25"/>
      <body name="front_left_leg">
        <geom name="aux_1" type="capsule" size="0.08" fromto="0 0 0 0.2 0.2 0"/>
        <body name="aux_1" pos="0.2 0.2 0">
          <joint name="hip_1" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="leg_1" type="capsule" size="0.08" fromto="0 0 0 0.2 0.2 0"/>
          <body pos="0.2 0.2 0">
            <joint name="ankle_1" type="hinge" axis="-1 1 0" range="30 70"/>
            <geom name="ankle_1" type="capsule" size="0.08" fromto="0 0 0 0.4 0.4 0"/>
            <geom name="foot_1" type="sphere" size="0.08" pos="0.4 0.4 0" mass="0"/>
          </body>
        </body>
      </body>
      <body name="front_right_leg">
        <geom name="aux_2" type="capsule" size="0.08" fromto="0 0 0 -0.2 0.2 0"/>
        <body name="aux_2" pos="-0.2 0.2 0">
          <joint name="hip_2" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="leg_2" type="capsule" size="0.08" fromto="0 0 0 -0.2 0.2 0"/>
          <body pos="-0.2 0.2 0">
            <joint name="ankle_2" type="hinge" axis="1 1 0" range="-70 -30"/>
            <geom name="ankle_2" type="capsule" size="0.08" fromto="0 0 0 -0.4 0.4 0"/>
            <geom name="foot_2" type="sphere" size="0.08" pos="-0.4 0.4 0" mass="0"/>
          </body>
        </body>
      </body>
      <body name="back_leg">
        <geom name="aux_3" type="capsule" size="0.08" fromto="0 0 0 -0.2 -0.2 0"/>
        <body name="aux_3" pos="-0.2 -0.2 0">
          <joint name="hip_3" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="leg_3" type="capsule" size="0.08" fromto="0 0 0 -0.2 -0.2 0"/>
          <body pos="-0.2 -0.2 0">
            <joint name="ankle_3" type="hinge" axis="-1 1 0" range="-70 -30"/>
            <geom name="ankle_3" type="capsule" size="0.08" fromto="0 0 0 -0.4 -0.4 0"/>
            <geom name="foot_3" type="sphere" size="0.08" pos="-0.4 -0.4 0" mass="0"/>
          </body>
        </body>
      </body>
      <body name="right_back_leg">
        <geom name="aux_4" type="capsule" size="0.08" fromto="0 0 0 0.2 -0.2 0"/>
        <body name="aux_4" pos="0.2 -0.2 0">
          <joint name="hip_4" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="leg_4" type="capsule" size="0.08" fromto="0 0 0 0.2 -0.2 0"/>
          <body pos="0.2 -0.2 0">
            <joint name="ankle_4" type="hinge" axis="1 1 0" range="30 70"/>
            <geom name="ankle_4" type="capsule" size="0.08" fromto="0 0 0 0.4 -0.4 0"/>
            <geom name="foot_4" type="sphere" size="0.08" pos="0.4 -0.4 0" mass="0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- floor: torso and feet -->
    <pair geom1="floor" geom2="torso"/>
    <pair geom1="floor" geom2="foot_1"/>
    <pair geom1="floor" geom2="foot_2"/>
    <pair geom1="floor" geom2="foot_3"/>
    <pair geom1="floor" geom2="foot_4"/>
    <!-- walls: torso and feet vs the four outer faces (sphere-plane) and the inner box -->
    <pair geom1="face_south" geom2="torso"/>
    <pair geom1="face_north" geom2="torso"/>
    <pair geom1="face_west" geom2="torso"/>
    <pair geom1="face_east" geom2="torso"/>
    <pair geom1="wall_inner" geom2="torso"/>
    <pair geom1="face_south" geom2="foot_1"/>
    <pair geom1="face_north" geom2="foot_1"/>
    <pair geom1="face_west" geom2="foot_1"/>
    <pair geom1="face_east" geom2="foot_1"/>
    <pair geom1="wall_inner" geom2="foot_1"/>
    <pair geom1="face_south" geom2="foot_2"/>
    <pair geom1="face_north" geom2="foot_2"/>
    <pair geom1="face_west" geom2="foot_2"/>
    <pair geom1="face_east" geom2="foot_2"/>
    <pair geom1="wall_inner" geom2="foot_2"/>
    <pair geom1="face_south" geom2="foot_3"/>
    <pair geom1="face_north" geom2="foot_3"/>
    <pair geom1="face_west" geom2="foot_3"/>
    <pair geom1="face_east" geom2="foot_3"/>
    <pair geom1="wall_inner" geom2="foot_3"/>
    <pair geom1="face_south" geom2="foot_4"/>
    <pair geom1="face_north" geom2="foot_4"/>
    <pair geom1="face_west" geom2="foot_4"/>
    <pair geom1="face_east" geom2="foot_4"/>
    <pair geom1="wall_inner" geom2="foot_4"/>
  </contact>

  <actuator>
    <motor name="hip_4" joint="hip_4" gear="1" ctrlrange="-30 30"/>
    <motor name="ankle_4" joint="ankle_4" gear="1" ctrlrange="-30 30"/>
    <motor name="hip_1" joint="hip_1" gear="1" ctrlrange="-30 30"/>
    <motor name="ankle_1" joint="ankle_1" gear="1" ctrlrange="-30 30"/>
    <motor name="hip_2" joint="hip_2" gear="1" ctrlrange="-30 30"/>
    <motor name="ankle_2" joint="ankle_2" gear="1" ctrlrange="-30 30"/>
    <motor name="hip_3" joint="hip_3" gear="1" ctrlrange="-30 30"/>
    <motor name="ankle_3" joint="ankle_3" gear="1" ctrlrange="-30 30"/>
  </actuator>

  <keyframe>
    <!-- brax's initial pose: standing, hips centred, ankles at +-1 rad -->
    <key name="home" qpos="0 0 0.55 1 0 0 0  0 1 0 -1 0 -1 0 1"/>
  </keyframe>
</mujoco>
