<!-- A planar car: a long, low chassis (ballast at axle height) on two driven wheels, so
     it climbs the 53-degree slopes without tipping over. One motor on a fixed tendon turns both
     wheels; its torque limit is set by the task so the car cannot climb the steepest
     part of the hill directly. The root body moves in the x-z plane. -->
<mujoco model="car">
  <asset>
    <material name="paint_red" rgba="0.85 0.15 0.12 1" specular="0.3" reflectance="0"/>
    <material name="paint_blue" rgba="0.15 0.35 0.85 1" specular="0.3" reflectance="0"/>
    <material name="tyre" rgba="0.08 0.08 0.08 1" specular="0.1" reflectance="0"/>
    <material name="hub" rgba="0.75 0.75 0.78 1" reflectance="0"/>
  </asset>
  <default>
    <geom solref="0.003 1"/>
    <default class="wheel">
      <joint type="hinge" axis="0 1 0" damping="0.00002"/>
      <!-- Contact bits 1 (the buffer stop) and 2 (the road). -->
      <geom type="cylinder" size="0.06 0.09" euler="90 0 0" material="tyre" mass="0.05"
            friction="1.5 0.005 0.0001" condim="3" margin="0.003" gap="0.003" contype="3"
            conaffinity="3"/>
    </default>
    <default class="decor">
      <geom contype="0" conaffinity="0" mass="0"/>
    </default>
  </default>
  <worldbody>
    <body name="chassis">
      <joint name="slide_x" type="slide" axis="1 0 0"/>
      <joint name="slide_z" type="slide" axis="0 0 1"/>
      <joint name="pitch" type="hinge" axis="0 1 0"/>
      <!-- The chassis meets the buffer stop (bit 1) but not the road: it never comes within
           2.5 cm of it (98,000 steps of five policies, 158 landings after jumps), and testing
           it against the heightfield cost a quarter of every physics step. -->
      <geom name="chassis" type="box" size="0.2 0.08 0.03" material="paint_red" mass="0.25"/>
      <geom name="ballast" class="decor" type="box" size="0.12 0.06 0.015" pos="0 0 -0.02" mass="0.75" rgba="0.2 0.2 0.2 1"/>
      <geom name="cabin" class="decor" type="box" size="0.07 0.075 0.03" pos="-0.02 0 0.06"
            material="paint_blue"/>
      <body name="rear_wheel" pos="-0.15 0 -0.03">
        <joint name="rear_wheel" class="wheel"/>
        <geom name="rear_wheel" class="wheel"/>
        <geom name="rear_hub" class="decor" type="cylinder" size="0.025 0.092" euler="90 0 0"
              material="hub"/>
      </body>
      <body name="front_wheel" pos="0.15 0 -0.03">
        <joint name="front_wheel" class="wheel"/>
        <geom name="front_wheel" class="wheel"/>
        <geom name="front_hub" class="decor" type="cylinder" size="0.025 0.092" euler="90 0 0"
              material="hub"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="drive">
      <joint joint="rear_wheel" coef="1"/>
      <joint joint="front_wheel" coef="1"/>
    </fixed>
  </tendon>
  <actuator>
    <motor name="throttle" tendon="drive" ctrlrange="-1 1" ctrllimited="true" gear="0.05"/>
  </actuator>
</mujoco>
