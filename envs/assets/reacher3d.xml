<!--
  Reacher3D: the dm_control reacher arm rebuilt as a standalone scene for a range sensor.

  Dynamics are dm_control's: the inertia comes only from its capsules and finger sphere (group 3,
  alpha 0, the only geoms in inertiagrouprange). What the sensor sees (groups 0-1, opaque) are massless boxes
  and a static post; contacts are off, so none of them ever touch. No target geom: goal markers
  never appear in a scan.
-->
<mujoco model="reacher3d">
  <compiler angle="degree" inertiafromgeom="true" inertiagrouprange="3 3"/>
  <option timestep="0.02" integrator="Euler">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0.01"/>
    <motor gear="0.05" ctrlrange="-1 1" ctrllimited="true"/>
    <geom contype="0" conaffinity="0"/>
    <default class="inertia">
      <!-- dm_control's geoms at the default density 1000: the only source of mass and inertia -->
      <geom group="3" rgba="0 0 0 0" density="1000"/>
    </default>
    <default class="visible">
      <geom group="1" density="0" rgba="0.7 0.5 0.3 1"/>
    </default>
  </default>

  <worldbody>
    <light name="light" directional="true" pos="0 0 1" dir="0 0 -1" diffuse="0.7 0.7 0.7"/>
    <!-- The floor reaches 1 m from the post (dm_control's arena is 0.3): the oblique sensor then
         sees ~14 misses per frame, the paper's Table 1. -->
    <geom name="ground" type="plane" size="1 1 0.1" group="0" density="0" rgba="0.25 0.35 0.45 1"/>
    <geom name="root" class="visible" type="cylinder" pos="0 0 0.025" size="0.03 0.025"
          rgba="0.5 0.5 0.5 1"/>

    <!-- link centres at z = 0.05, so the 0.03 half-height boxes top out at z = 0.08 -->
    <body name="arm" pos="0 0 0.05">
      <joint name="shoulder"/>
      <geom name="arm_inertia" class="inertia" type="capsule" fromto="0 0 0 0.12 0 0" size="0.01"/>
      <geom name="link1" class="visible" type="box" pos="0.06 0 0" size="0.06 0.02 0.03"/>
      <body name="hand" pos="0.12 0 0">
        <joint name="wrist" limited="true" range="-160 160"/>
        <geom name="hand_inertia" class="inertia" type="capsule" fromto="0 0 0 0.1 0 0" size="0.01"/>
        <geom name="link2" class="visible" type="box" pos="0.06 0 0" size="0.06 0.018 0.03"/>
        <body name="finger" pos="0.12 0 0">
          <geom name="finger_inertia" class="inertia" type="sphere" size="0.01"/>
          <geom name="finger" class="visible" type="box" size="0.022 0.022 0.022"
                rgba="0.7 0.2 0.2 1"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder" joint="shoulder"/>
    <motor name="wrist" joint="wrist"/>
  </actuator>
</mujoco>
