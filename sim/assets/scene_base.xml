<!--
  The world every task scene shares: floor, table (its top is the robot base plane, z = 0),
  lights, and the fixed RGB-D camera at an Azure-Kinect-like pose (about 0.85 m from the
  workspace, looking down at it; 59 deg vertical field of view as the Kinect's 720p colour
  mode). The arm (panda_finger.xml) and one task object (objects/*.xml) are attached to this
  by pbhw.sim.scene.
-->
<mujoco model="pbhw_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <statistic extent="1.0" center="0.45 0 0.2"/>
  <visual>
    <!-- What each setting costs in the software renderer: docs/sim.md, "Rendering". 24 x 12 is
         the coarsest tessellation at which the finger camera's colour detector still matches
         the dial's cylinder. -->
    <quality offsamples="0" shadowsize="0" numslices="24" numstacks="12"/>
    <map znear="0.001" zfar="20"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <default>
    <default class="env">
      <geom contype="1" conaffinity="2" condim="3" friction="0.8 0.005 0.0001"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.55 0.55 0.57" rgb2="0.5 0.5 0.52"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="table" rgba="0.62 0.5 0.38 1"/>
  </asset>
  <worldbody>
    <light name="ceiling" pos="0.4 0 2.0" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="table" type="box" pos="0.45 0 -0.025" size="0.55 0.6 0.025" material="table"
          class="env"/>
    <!-- The floor after the table: geoms are drawn in this order, so what the table hides of
         the floor is rejected by the depth test before it is shaded (the images are the same). -->
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor" class="env"/>
    <camera name="fixed_cam" pos="1.05 -0.476 0.59" fovy="59" mode="fixed"
            xyaxes="0.6549 0.7557 0 -0.391 0.3388 0.8558"/>
    <site name="fixed_cam_site" pos="1.05 -0.476 0.59" size="0.01" group="4"/>
    <frame name="object_mount" pos="0.58 0 0"/>
  </worldbody>
</mujoco>
