<!-- The warehouse hall: a concrete floor, four walls and one light. The task adds the
     shelving (one mesh per rack module, boxes in a second mesh), the clutter and the
     robot, and lays them out at every reset. -->
<mujoco model="warehouse">
  <include file="../common/visual.xml"/>
  <include file="../common/materials.xml"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <asset>
    <material name="concrete" rgba="0.62 0.62 0.6 1" specular="0" reflectance="0"/>
    <material name="rack" rgba="0.95 0.45 0.1 1" specular="0.1" reflectance="0"/>
    <material name="cardboard" rgba="0.7 0.55 0.35 1" specular="0" reflectance="0"/>
    <material name="pallet" rgba="0.6 0.45 0.25 1" specular="0" reflectance="0"/>
    <material name="wall_north" rgba="0.75 0.8 0.85 1" specular="0" reflectance="0"/>
    <material name="wall_south" rgba="0.85 0.8 0.6 1" specular="0" reflectance="0"/>
    <material name="wall_east" rgba="0.6 0.75 0.65 1" specular="0" reflectance="0"/>
    <material name="wall_west" rgba="0.8 0.65 0.7 1" specular="0" reflectance="0"/>
  </asset>
  <worldbody>
    <light name="ceiling" pos="0 0 8" dir="0 0.3 -1" directional="true" castshadow="false"
           diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="20 20 10" material="concrete" contype="1"
          conaffinity="2" friction="1.0 0.005 0.0001"/>
    <camera name="overview" pos="0 0 25" xyaxes="1 0 0 0 1 0" fovy="60"/>
  </worldbody>
</mujoco>
