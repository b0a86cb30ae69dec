<!--
  Dial knob on a panel (task turn_dial): the knob turns about the panel normal (x, facing the
  robot) with the friction of a stiff potentiometer (0.15 Nm: the fin resists ~3.5 N at the
  press point, so a touch is felt before the dial turns; at 0.02 Nm the touch itself turned
  it) and damping; a radial fin points sideways (-y)
  at 0 deg. Pressing the fin down with the fingertip turns the dial. The knob stands 4 cm
  proud of the panel so the finger on the fin stays > 1 cm from the panel face (the LED's
  near field would otherwise light the panel and pull p_c off the contact).
  Success: turned > 60 deg. Reward sensor: a potentiometer on the shaft (joint "dial_joint").
-->
<mujoco model="dial">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="object">
      <geom contype="1" conaffinity="2" condim="3" friction="0.9 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="dial_panel" childclass="object">
      <geom name="dial_panel" type="box" pos="0.03 0 0.1" size="0.03 0.07 0.1" rgba="0.2 0.3 0.6 1" mass="0.8"/>
      <body name="dial_knob" pos="0 0 0.15">
        <joint name="dial_joint" type="hinge" axis="1 0 0" range="0 4.712" damping="0.005"
               frictionloss="0.15" armature="1e-4" limited="true"
               solreffriction="0.002 1" solimpfriction="0.999 0.999 0.001" solreflimit="0.004 1"/>
        <geom name="dial_knob" type="cylinder" fromto="0 0 0 -0.04 0 0" size="0.02" rgba="0.1 0.1 0.1 1" mass="0.02"/>
        <geom name="dial_fin" type="box" pos="-0.034 -0.03 0" size="0.006 0.03 0.006" rgba="0.95 0.6 0.1 1" mass="0.008"/>
        <site name="dial_fin_end" pos="-0.034 -0.05 0.006" size="0.002" group="4"/>
        <!-- Where a fingertip presses the fin: 1.5 cm in from its end, the skin fully on it. -->
        <site name="dial_fin_press" pos="-0.034 -0.035 0.006" size="0.002" group="4"/>
      </body>
      <site name="target_far" pos="-0.01 0 0.15" size="0.003" group="4"/>
    </body>
  </worldbody>
</mujoco>
