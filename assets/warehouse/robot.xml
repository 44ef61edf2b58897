<!-- A youBot-sized differential-drive base: two driven wheels on contacts, two
     frictionless casters, and a forward-looking RGB camera on a short mast. Forward is
     +x. The task turns (linear, angular) velocity commands into wheel speeds. -->
<mujoco model="robot">
  <default>
    <default class="robot">
      <geom contype="2" conaffinity="1" condim="3" friction="1.0 0.005 0.0001"/>
      <default class="drive_wheel">
        <geom type="cylinder" size="0.06 0.025" zaxis="0 1 0" mass="1.0" rgba="0.1 0.1 0.1 1"
              condim="6" friction="1.2 0.01 0.0001" priority="1"/>
        <joint type="hinge" axis="0 1 0" damping="0.01" armature="0.002"/>
      </default>
      <default class="caster">
        <geom type="sphere" size="0.03" mass="0.2" rgba="0.3 0.3 0.3 1" condim="1"
              priority="1" friction="0 0 0"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.06" childclass="robot">
      <geom name="chassis" type="box" size="0.29 0.19 0.06" pos="0 0 0.06" mass="20"
            rgba="0.95 0.75 0.1 1"/>
      <geom name="mast" type="box" size="0.03 0.03 0.15" pos="0.2 0 0.27" mass="0.5"
            rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
      <camera name="eye" pos="0.24 0 0.4" xyaxes="0 -1 0 0 0 1" fovy="60"/>
      <body name="left_wheel" pos="0 0.215 0">
        <joint name="left_wheel" class="drive_wheel"/>
        <geom name="left_wheel" class="drive_wheel"/>
      </body>
      <body name="right_wheel" pos="0 -0.215 0">
        <joint name="right_wheel" class="drive_wheel"/>
        <geom name="right_wheel" class="drive_wheel"/>
      </body>
      <geom name="front_caster" class="caster" pos="0.22 0 -0.03"/>
      <geom name="rear_caster" class="caster" pos="-0.22 0 -0.03"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="left_wheel" joint="left_wheel" kv="8" forcerange="-6 6"/>
    <velocity name="right_wheel" joint="right_wheel" kv="8" forcerange="-6 6"/>
  </actuator>
</mujoco>
