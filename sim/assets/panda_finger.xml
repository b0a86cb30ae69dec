<!--
  pbhw arm model: a torque-actuated Franka Panda (FER) with a rigid finger-vision finger in
  place of the Franka Hand.

  This file is the single source of kinematics and dynamics: MuJoCo simulates it (attached into
  the task scenes) and Pinocchio loads it with pinocchio.buildModelFromMJCF.

  * Kinematics: Franka's published Craig-DH parameters (d1 = 0.333, d3 = 0.316, a4 = 0.0825,
    a5 = -0.0825, d5 = 0.384, a7 = 0.088, d_F = 0.107 m), written as body offsets.
  * Inertias: the identified link parameters of Gaz et al., "Dynamic Identification of the
    Franka Emika Panda Robot With Retrieval of Feasible Parameters Using Penalty-Based
    Optimization", IEEE RA-L 2019 (the values MuJoCo Menagerie also uses).
  * Joint limits, velocity and torque limits: Franka's datasheet (see pbhw/franka_constants.py).
  * Actuators: 7 torque motors, ctrlrange +-87 Nm (joints 1-4) and +-12 Nm (joints 5-7).
    The commanded torque excludes gravity; the simulator's gravity compensation stands in for
    the robot adding it (gravcomp on every moving body).
  * Joint friction: what is left after Franka's joint-torque loop, of the order of Gaz et al.'s
    low-speed friction: viscous damping 0.2-0.6 Nm s/rad, Coulomb friction 0.05-0.15 Nm, and
    reflected rotor inertia (armature) 0.02-0.1 kg m^2.
  * The finger: a 0.5 kg rigid finger, rotated -45 deg about the flange z-axis as the Franka
    Hand is, carrying a camera under a transparent silicone skin that looks out along the
    finger (+z of the finger frame) and a red LED beside it. The end-effector frame
    "fingertip" is the centre of the skin's outer surface, z along the finger.
  * Collision: capsules around each link (the arm only collides with the environment, never
    with itself, which keeps contact detection cheap), a soft skin pad at the tip.
-->
<mujoco model="panda_finger">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>
  <statistic extent="1.0" center="0.4 0 0.3"/>
  <visual>
    <!-- MuJoCo's offscreen multisampling and shadows cost ~20x per frame on a software
         renderer (FACTS.md); the finger camera needs a near clip of 1 mm. -->
    <quality offsamples="0" shadowsize="0"/>
    <map znear="0.001" zfar="20"/>
  </visual>

  <default>
    <default class="arm">
      <joint type="hinge" axis="0 0 1" limited="true"/>
      <!-- contype 2 / conaffinity 1: collides with the environment (contype 1 / conaffinity 2),
           never with another arm link. -->
      <geom type="capsule" contype="2" conaffinity="1" condim="3" friction="0.6 0.005 0.0001"
            rgba="0.92 0.93 0.94 1" group="1" density="0"/>
      <motor ctrllimited="true"/>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="arm">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom name="link0_c" fromto="0 0 0.03 0 0 0.22" size="0.075"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1" range="-2.8973 2.8973" damping="0.6" frictionloss="0.15" armature="0.1"/>
        <geom name="link1_c" fromto="0 0 -0.10 0 0 0" size="0.065"/>
        <body name="link2" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
          <joint name="joint2" range="-1.7628 1.7628" damping="0.6" frictionloss="0.15" armature="0.1"/>
          <geom name="link2_c" fromto="0 0 0 0 -0.21 0" size="0.065"/>
          <body name="link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
            <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2"
                      fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
            <joint name="joint3" range="-2.8973 2.8973" damping="0.5" frictionloss="0.12" armature="0.08"/>
            <geom name="link3_c" fromto="0 0 -0.11 0.0825 0 -0.02" size="0.06"/>
            <body name="link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
              <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2"
                        fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
              <joint name="joint4" range="-3.0718 -0.0698" damping="0.5" frictionloss="0.12" armature="0.08"/>
              <geom name="link4_c" fromto="0 0 0 -0.0825 0.25 0" size="0.06"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
                <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2"
                          fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-04"/>
                <joint name="joint5" range="-2.8973 2.8973" damping="0.2" frictionloss="0.05" armature="0.02"/>
                <geom name="link5_c" fromto="0 0.08 -0.22 0 0 -0.03" size="0.05"/>
                <body name="link6" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                  <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2"
                            fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                  <joint name="joint6" range="-0.0175 3.7525" damping="0.2" frictionloss="0.05" armature="0.02"/>
                  <geom name="link6_c" fromto="0 0 0 0.088 0 0" size="0.05"/>
                  <body name="link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                    <inertial mass="0.735522" pos="1.0517e-2 -4.252e-3 6.1597e-2"
                              fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                    <joint name="joint7" range="-2.8973 2.8973" damping="0.2" frictionloss="0.05" armature="0.02"/>
                    <geom name="link7_c" fromto="0 0 0.01 0 0 0.08" size="0.045"/>
                    <site name="flange" pos="0 0 0.107" size="0.005" rgba="0.2 0.2 0.2 0.5" group="4"/>
                    <body name="finger" pos="0 0 0.107" quat="0.9238795325112867 0 0 -0.3826834323650898" gravcomp="1">
                      <inertial mass="0.5" pos="0 0 0.04" diaginertia="6e-4 6e-4 3e-4"/>
                      <geom name="finger_mount" type="cylinder" pos="0 0 0.01" size="0.035 0.01"
                            rgba="0.25 0.25 0.25 1"/>
                      <!-- The body is no wider than the skin (19 mm across y). 32 mm wide, it
                           overhung the skin by 6.5 mm a side, and a part tilting under the
                           finger (the dial's fin past ~55 deg) wedged against that overhang. -->
                      <geom name="finger_body" type="box" pos="0 0 0.06" size="0.012 0.0095 0.04"
                            rgba="0.25 0.25 0.25 1"/>
                      <!-- The transparent skin: a soft, high-friction pad over the camera, sized
                           to the camera's view at the skin plane (26.7 x 20 mm at fovy 90 deg,
                           1 cm behind it). It sits in geom group 3, which the finger camera does
                           not render, so the camera sees through it. -->
                      <geom name="finger_skin" type="box" pos="0 0 0.106" size="0.013 0.0095 0.004"
                            rgba="0.85 0.92 1 0.25" group="3" friction="1.0 0.01 0.0001"
                            solref="0.004 1" solimp="0.9 0.97 0.001"/>
                      <site name="fingertip" pos="0 0 0.110" size="0.003" rgba="1 0.5 0 0.6" group="4"/>
                      <!-- Camera under the skin looking out along the finger: MuJoCo cameras look
                           along their -z, so camera z = finger -z. -->
                      <camera name="finger_cam" pos="0 0 0.100" xyaxes="1 0 0 0 -1 0" fovy="90"/>
                      <site name="finger_cam_site" pos="0 0 0.100" size="0.002" group="4"/>
                      <!-- The blinking red LED beside the camera: lights only what is within about
                           1 cm of the skin (steep quadratic attenuation). Toggled by the sensor
                           board. -->
                      <light name="finger_led" pos="0.010 0 0.101" dir="0 0 1" diffuse="1 0 0"
                             specular="0 0 0" ambient="0 0 0" cutoff="70" exponent="1"
                             attenuation="1 0 20000" castshadow="false" active="false"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor class="arm" name="actuator1" joint="joint1" ctrlrange="-87 87"/>
    <motor class="arm" name="actuator2" joint="joint2" ctrlrange="-87 87"/>
    <motor class="arm" name="actuator3" joint="joint3" ctrlrange="-87 87"/>
    <motor class="arm" name="actuator4" joint="joint4" ctrlrange="-87 87"/>
    <motor class="arm" name="actuator5" joint="joint5" ctrlrange="-12 12"/>
    <motor class="arm" name="actuator6" joint="joint6" ctrlrange="-12 12"/>
    <motor class="arm" name="actuator7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>

  <keyframe>
    <!-- Franka's "ready" pose: finger pointing down, above the table. -->
    <key name="ready" qpos="0 -0.785398 0 -2.356194 0 1.570796 0.785398"/>
  </keyframe>
</mujoco>
