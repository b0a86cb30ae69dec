<!--
  Ketchup bottle with a hinged flip cap (task open_cap). The bottle is clamped to the table.
  The lid hinges at the rim on the far side (+x, away from the robot) and carries a push tab
  behind the hinge: pressing the tab down with the fingertip tips the lid up (a push-open
  flip cap, operable by a finger pointing down). The living hinge is modelled as an
  over-centre tendon spring: below about 55 deg it snaps the lid shut (about 0.08 Nm holding
  torque); beyond it the lid flips open to its stop at 150 deg and stays there.
  Success: cap angle > 90 deg, held. Reward sensor: a flex sensor across the hinge reads the
  lid angle (joint "cap_hinge", 0 = closed).
-->
<mujoco model="ketchup_bottle">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="object">
      <geom contype="1" conaffinity="2" condim="3" friction="0.9 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="bottle" childclass="object">
      <geom name="bottle_body" type="cylinder" pos="0 0 0.075" size="0.032 0.075" rgba="0.75 0.08 0.05 1" mass="0.4"/>
      <geom name="bottle_neck" type="cylinder" pos="0 0 0.165" size="0.022 0.015" rgba="0.75 0.08 0.05 1" mass="0.02"/>
      <geom name="cap_base" type="cylinder" pos="0 0 0.188" size="0.025 0.008" rgba="0.95 0.95 0.95 1" mass="0.005"/>
      <site name="cap_spring_anchor" pos="0.0309 0 0.1862" size="0.001" group="4"/>
      <body name="cap_lid" pos="0.024 0 0.196">
        <joint name="cap_hinge" type="hinge" axis="0 1 0" range="0 2.618" damping="0.0004"
               armature="2e-5" limited="true" solreflimit="0.004 1"/>
        <geom name="cap_lid" type="cylinder" pos="-0.024 0 0.005" size="0.025 0.005" rgba="0.95 0.95 0.95 1" mass="0.003"/>
        <geom name="cap_tab" type="box" pos="0.012 0 0.010" size="0.008 0.009 0.004" rgba="0.3 0.7 0.95 1" mass="0.0005"/>
        <site name="cap_spring" pos="-0.010 0 0" size="0.001" group="4"/>
        <site name="cap_tab_site" pos="0.014 0 0.014" size="0.002" group="4"/>
      </body>
      <site name="target_far" pos="0 0 0.12" size="0.003" group="4"/>
    </body>
  </worldbody>
  <tendon>
    <spatial name="cap_spring" stiffness="1600" springlength="0.01" width="0.0005">
      <site site="cap_spring_anchor"/>
      <site site="cap_spring"/>
    </spatial>
  </tendon>
</mujoco>
