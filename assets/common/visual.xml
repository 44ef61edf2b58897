<!-- Fast observation rendering: no shadow map, no multisampling, and an offscreen
     buffer the renderer resizes to the largest image it draws. -->
<mujoco model="visual">
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="64" offheight="64"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
    <map znear="0.05" zfar="40"/>
  </visual>
</mujoco>
