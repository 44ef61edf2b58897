<!-- Shared textures and materials. Reflectance stays 0: planar reflections cost a
     second scene pass per frame. Scenes use a backdrop box, not a skybox (which costs
     about 15% of a 64x64 frame under llvmpipe). -->
<mujoco model="materials">
  <asset>
    <texture name="grass" type="2d" builtin="checker" rgb1="0.30 0.62 0.25" rgb2="0.27 0.57 0.22"
             width="64" height="64"/>
    <material name="grass" texture="grass" texrepeat="8 8" reflectance="0"/>
    <material name="sky" rgba="0.45 0.65 0.9 1" emission="0.25" specular="0" reflectance="0"/>
    <material name="lawn" rgba="0.27 0.55 0.22 1" specular="0" reflectance="0"/>
    <material name="hill" rgba="0.33 0.62 0.27 1" specular="0.1" reflectance="0"/>
    <material name="earth" rgba="0.55 0.42 0.28 1" reflectance="0"/>
    <material name="stone" rgba="0.45 0.45 0.48 1" reflectance="0"/>
    <material name="pole" rgba="0.9 0.9 0.9 1" reflectance="0"/>
    <material name="flag" rgba="1.0 0.8 0.1 1" reflectance="0"/>
  </asset>
</mujoco>
