<!-- A small rear-wheel-drive car: chassis on a free joint (added where the scene attaches it), front wheels on steering hinges,
     four wheels rolling on their contacts. Forward is +x, left is +y. The task sets the
     brakes through the wheels' joint damping. -->
<mujoco model="car">
  <default>
    <default class="car">
      <geom contype="2" conaffinity="0" friction="1.2 0.01 0.0001" condim="3"/>
      <default class="wheel">
        <geom type="cylinder" size="0.12 0.05" zaxis="0 1 0" mass="0.6" rgba="0.1 0.1 0.1 1"
              condim="6" priority="1" friction="1.2 0.01 0.0001"/>
        <joint type="hinge" axis="0 1 0" damping="0.004" armature="0.001"/>
      </default>
      <default class="steer">
        <joint type="hinge" axis="0 0 1" range="-26 26" limited="true" damping="0.5"
               armature="0.001"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="chassis" pos="0 0 0.14" childclass="car">
      <geom name="body" type="box" size="0.45 0.2 0.06" pos="0 0 0.06" mass="12"
            rgba="0.85 0.1 0.1 1"/>
      <geom name="cabin" type="box" size="0.16 0.15 0.05" pos="-0.05 0 0.16" mass="1"
            rgba="0.2 0.25 0.35 1" contype="0"/>
      <geom name="nose" type="box" size="0.04 0.17 0.03" pos="0.43 0 0.05" mass="0.2"
            rgba="0.95 0.9 0.2 1" contype="0"/>
      <body name="front_left_steer" pos="0.32 0.27 0">
        <joint name="front_left_steer" class="steer"/>
        <inertial pos="0 0 0" mass="0.2" diaginertia="0.001 0.001 0.001"/>
        <body name="front_left_wheel">
          <joint name="front_left_wheel" class="wheel"/>
          <geom name="front_left_wheel" class="wheel"/>
        </body>
      </body>
      <body name="front_right_steer" pos="0.32 -0.27 0">
        <joint name="front_right_steer" class="steer"/>
        <inertial pos="0 0 0" mass="0.2" diaginertia="0.001 0.001 0.001"/>
        <body name="front_right_wheel">
          <joint name="front_right_wheel" class="wheel"/>
          <geom name="front_right_wheel" class="wheel"/>
        </body>
      </body>
      <body name="rear_left_wheel" pos="-0.32 0.27 0">
        <joint name="rear_left_wheel" class="wheel"/>
        <geom name="rear_left_wheel" class="wheel"/>
      </body>
      <body name="rear_right_wheel" pos="-0.32 -0.27 0">
        <joint name="rear_right_wheel" class="wheel"/>
        <geom name="rear_right_wheel" class="wheel"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="steer_left" joint="front_left_steer" kp="40" ctrlrange="-0.45 0.45"/>
    <position name="steer_right" joint="front_right_steer" kp="40" ctrlrange="-0.45 0.45"/>
    <motor name="drive_left" joint="rear_left_wheel" gear="1" ctrlrange="0 6"/>
    <motor name="drive_right" joint="rear_right_wheel" gear="1" ctrlrange="0 6"/>
  </actuator>
</mujoco>
