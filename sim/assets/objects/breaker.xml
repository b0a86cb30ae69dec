<!--
  Circuit breaker (task turn_breaker), a rocker toggle on top of its housing: the rocker
  pivots about -y; at -15 deg (off) its robot-side end is raised, at +15 deg (on) it is
  pressed down. An over-centre tendon spring makes it bistable (about 0.1 Nm holding torque
  at either stop): pressed past centre it snaps on and stays on. "Up" in the task's success
  rule is the breaker's on side (the rocker's marked end pressed, the switch latched on).
  Reward sensor: the breaker's output voltage, present when the rocker is past centre
  (joint "breaker_lever").
-->
<mujoco model="breaker">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="object">
      <geom contype="1" conaffinity="2" condim="3" friction="0.9 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="breaker_housing" childclass="object">
      <geom name="breaker_housing" type="box" pos="0.03 0 0.04" size="0.035 0.04 0.04" rgba="0.85 0.85 0.8 1" mass="0.6"/>
      <site name="breaker_spring_anchor" pos="0.03 0 0.068" size="0.001" group="4"/>
      <body name="breaker_lever" pos="0.03 0 0.088">
        <joint name="breaker_lever" type="hinge" axis="0 -1 0" range="-0.2618 0.2618" damping="0.001"
               armature="2e-5" limited="true" solreflimit="0.004 1"/>
        <geom name="breaker_rocker" type="box" pos="0 0 0" size="0.03 0.015 0.005" rgba="0.1 0.1 0.1 1" mass="0.01"/>
        <geom name="breaker_mark" type="box" pos="-0.024 0 0.0045" size="0.005 0.012 0.001" rgba="0.9 0.1 0.1 1" mass="0.001"/>
        <site name="breaker_spring" pos="0 0 0.008" size="0.001" group="4"/>
        <site name="breaker_front" pos="-0.024 0 0.006" size="0.002" group="4"/>
      </body>
      <site name="target_far" pos="0.03 0 0.06" size="0.003" group="4"/>
    </body>
  </worldbody>
  <tendon>
    <spatial name="breaker_spring" stiffness="4200" springlength="0.012" width="0.0005">
      <site site="breaker_spring_anchor"/>
      <site site="breaker_spring"/>
    </spatial>
  </tendon>
</mujoco>
