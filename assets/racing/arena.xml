<!-- The racing ground: grass to the edge of the playfield, and three road meshes whose
     vertices the task rewrites at every reset (tiles in two shades, red and white kerbs).
     The road is drawn only; whether the car is on it is computed from the track. -->
<mujoco model="racing">
  <include file="../common/visual.xml"/>
  <include file="../common/materials.xml"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <asset>
    <material name="road" rgba="0.42 0.42 0.42 1" specular="0" reflectance="0"/>
    <material name="road_dark" rgba="0.38 0.38 0.38 1" specular="0" reflectance="0"/>
    <material name="kerb_red" rgba="0.85 0.1 0.1 1" specular="0" reflectance="0"/>
    <material name="lawn_dark" rgba="0.24 0.5 0.2 1" specular="0" reflectance="0"/>
    <material name="kerb_white" rgba="0.95 0.95 0.95 1" specular="0" reflectance="0"/>
  </asset>
  <worldbody>
    <!-- no shadows: seen from above they add little, and the flat road layers would self-shadow -->
    <light name="sun" pos="0 0 30" dir="0.2 0.3 -1" directional="true" castshadow="false"
           diffuse="0.55 0.55 0.55"/>
    <geom name="grass" type="plane" size="60 60 0.1" material="lawn" friction="1.0 0.005 0.0001"
          contype="1" conaffinity="2"/>
    <!-- Follows the car (the task writes its pose each frame). The task makes both cameras
         orthographic (PyMJCF does not know the attribute): fovy is then metres across. -->
    <camera name="follow" mode="fixed" pos="0 0 20" xyaxes="1 0 0 0 1 0"
            fovy="14"/>
    <camera name="overview" mode="fixed" pos="0 0 80" xyaxes="1 0 0 0 1 0"
            fovy="96"/>
  </worldbody>
</mujoco>
