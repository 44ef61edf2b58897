<!-- The valley: one heightfield whose elevation the task fills from the classic
     profile, a buffer stop at the left end, the goal flag and a side-view camera. -->
<mujoco model="mountain_car">
  <include file="../common/visual.xml"/>
  <include file="../common/materials.xml"/>
  <!-- Stiff contacts (solref time constant 2 timesteps): MuJoCo's default 0.02 s lets the
       wheels sink and rebound, which costs the coasting car ~30% of its energy per swing;
       this costs ~10%. -->
  <option timestep="0.0015" integrator="implicitfast"/>
  <default>
    <geom solref="0.003 1"/>
  </default>
  <asset>
    <hfield name="hill" nrow="2" ncol="256" size="2.0 0.3 1.8 0.1"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 -3 5" dir="0.2 0.5 -0.85" directional="true" castshadow="true"
           diffuse="0.6 0.6 0.6"/>
    <camera name="side" pos="-0.6 -4.4 0.95" xyaxes="1 0 0 0 0 1" fovy="47"/>
    <geom name="backdrop" type="box" size="8 0.05 5" pos="0 6 1" material="sky" contype="0"
          conaffinity="0"/>
    <geom name="ground" type="box" size="6 3 0.05" pos="0 0 -0.15" material="lawn" contype="0"
          conaffinity="0"/>
    <!-- Collision only (group 3 is not drawn); the task adds a visual mesh of the same profile.
         Contact bit 2 is the road: only the car's wheels carry it (car.xml). -->
    <geom name="hill" type="hfield" hfield="hill" pos="-0.6 0 0" group="3" rgba="0.3 0.6 0.25 1"
          friction="1.5 0.005 0.0001" contype="2" conaffinity="2"/>
    <!-- A buffer stop at the left end, its face square to the road (the task places it):
         the car hits it head-on and stops, as Gymnasium's car does at x = -1.2, instead of
         being launched up a vertical wall. Frictionless, inelastic (damping ratio 2). -->
    <geom name="left_wall" type="box" size="0.05 0.3 0.25" material="stone" condim="1"
          priority="1" solref="0.003 2"/>
    <body name="flag" pos="0.9 0 0">
      <geom name="flag_pole" type="cylinder" size="0.012 0.2" pos="0 0.12 0.2" material="pole"
            contype="0" conaffinity="0"/>
      <geom name="flag_cloth" type="box" size="0.07 0.005 0.045" pos="0.07 0.12 0.355"
            material="flag" contype="0" conaffinity="0"/>
    </body>
    <site name="car_mount" pos="-1.0 0 0.2"/>
  </worldbody>
</mujoco>
