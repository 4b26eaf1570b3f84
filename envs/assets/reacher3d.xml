<!-- torchrl-ood's seven-joint 3-D reaching arm (torchrl_ood.envs.reacher3d): shoulder pan / lift / roll, elbow,
     forearm roll, wrist flex / roll; motors in [-1, 1]; gravity on, so link masses load the joints; no contacts.
     The goal is a mocap body (its position is part of MuJoCo's state). Lengths in m, masses from density 1000. -->
<mujoco model="reacher3d">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" damping="0.5" armature="0.002"/>
    <geom type="capsule" contype="0" conaffinity="0" density="1000" rgba="0.7 0.7 0.75 1"/>
    <motor ctrlrange="-1 1"/>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.7" size="1.2 1.2 0.05" rgba="0.9 0.9 0.9 1"/>
    <geom name="pedestal" type="cylinder" fromto="0 0 -0.7 0 0 -0.06" size="0.06" rgba="0.3 0.3 0.35 1"/>
    <body name="shoulder" pos="0 0 0">
      <joint name="shoulder_pan" axis="0 0 1" range="-2 2" damping="2" armature="0.02"/>
      <geom name="shoulder" type="sphere" size="0.06"/>
      <body name="upper_arm" pos="0 0 0">
        <joint name="shoulder_lift" axis="0 -1 0" range="-1.6 1.6" damping="2" armature="0.02"/>
        <joint name="upper_arm_roll" axis="1 0 0" range="-1.6 1.6" damping="0.5" armature="0.005"/>
        <geom name="upper_arm" fromto="0 0 0 0.3 0 0" size="0.035"/>
        <body name="forearm" pos="0.3 0 0">
          <joint name="elbow_flex" axis="0 -1 0" range="-2.5 2.5" damping="1" armature="0.01"/>
          <joint name="forearm_roll" axis="1 0 0" range="-1.6 1.6"/>
          <geom name="forearm" fromto="0 0 0 0.28 0 0" size="0.03"/>
          <body name="wrist" pos="0.28 0 0">
            <joint name="wrist_flex" axis="0 -1 0" range="-2 2" damping="0.2"/>
            <joint name="wrist_roll" axis="1 0 0" range="-1.6 1.6" damping="0.2"/>
            <geom name="wrist" fromto="0 0 0 0.07 0 0.03" size="0.025"/>
            <body name="fingertip" pos="0.07 0 0.03">
              <geom name="fingertip" type="sphere" size="0.02" rgba="0.9 0.4 0.2 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="goal" mocap="true" pos="0.4 0 0">
      <geom name="goal" type="sphere" size="0.025" rgba="0.2 0.8 0.2 0.6"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" gear="10"/>
    <motor name="shoulder_lift" joint="shoulder_lift" gear="20"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll" gear="5"/>
    <motor name="elbow_flex" joint="elbow_flex" gear="10"/>
    <motor name="forearm_roll" joint="forearm_roll" gear="2"/>
    <motor name="wrist_flex" joint="wrist_flex" gear="2"/>
    <motor name="wrist_roll" joint="wrist_roll" gear="1"/>
  </actuator>
</mujoco>
