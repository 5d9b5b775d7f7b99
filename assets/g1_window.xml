<!--
  g1_window.xml: HumanoidBench g1-window-v0 (Unitree G1 with three-finger hands, torque control, window-wiping task)
  rebuilt as a single mesh-free MJCF for MuJoCo MJX (impl='jax').
  Sources: HumanoidBench (MIT, https://github.com/carlosferrazza/humanoid-bench) g1_torque.xml, window.xml,
  g1_torque_window.xml, floor.xml; robot from the Unitree G1 description (BSD-3-Clause, Unitree Robotics).
  Mesh collision geoms are replaced by MuJoCo's capsule fits; contacts restricted by contype/conaffinity bits.
  Every deviation from the reference and the licences: see assets/README.md, assets/LICENSE-*.
-->
<mujoco model="g1_window">
  <compiler angle="radian" autolimits="true" />
  <option timestep="0.002" iterations="100" ls_iterations="50" solver="Newton">
    <flag eulerdamp="enable" />
  </option>
  <visual>
    <global ellipsoidinertia="true" offwidth="1280" offheight="720" />
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5" specular="0 0 0" />
  </visual>
  <default>
    <default class="g1">
      <site rgba="1 0 0 1" size="0.01" group="5" />
      <joint damping="0.5" armature="0.01" frictionloss="0.1" />
      <!-- robot primitives are their own visuals (group 1); by default they take part in no contact -->
      <geom group="1" contype="0" conaffinity="0" material="metallic" />
      <default class="arm_joint">
        <motor ctrlrange="-20 20" />
      </default>
      <default class="hand_joint">
        <motor ctrlrange="-0.7 0.7" />
      </default>
      <default class="robot_arm">
        <geom contype="32" conaffinity="2" />
      </default>
      <default class="robot_hand">
        <geom contype="16" conaffinity="6" />
      </default>
      <default class="foot">
        <geom type="sphere" size="0.001" group="3" contype="8" conaffinity="1" />
      </default>
    </default>
    <default class="visual">
      <geom group="2" contype="0" conaffinity="0" density="0.001" material="metallic" />
    </default>
    <default class="collision">
      <geom group="3" />
      <default class="window_pane">
        <geom contype="2" conaffinity="52" />
      </default>
      <default class="window_frame">
        <geom type="box" group="1" material="steel_cover" contype="64" conaffinity="4" />
      </default>
      <default class="tool">
        <geom contype="4" conaffinity="83" />
      </default>
    </default>
  </default>
  <asset>
    <material name="metallic" rgba="0.7 0.7 0.7 1" />
    <material name="black" rgba="0.2 0.2 0.2 1" />
    <material name="steel_cover" rgba="0.55 0.57 0.6 1" specular="0.5" shininess="0.5" />
    <material name="MatPlane" rgba="0.45 0.5 0.55 1" reflectance="0.1" />
  </asset>
  <worldbody>
    <light pos="0 0 10" dir="0 0 -1" directional="true" ambient="0.1 0.1 0.1" diffuse="0.5 0.5 0.5" specular="0.3 0.3 0.3" />
    <geom name="floor" size="20 20 1" type="plane" contype="1" conaffinity="12" material="MatPlane" />
    <!-- fixed side camera for videos: from (-0.9, -2.6, 1.5) looking at (0.5, 0, 0.9) -->
    <camera name="side" pos="-0.9 -2.6 1.5" xyaxes="0.8805 -0.4741 0 0.0944 0.1753 0.98" mode="fixed" />
    <body name="pelvis" pos="0 0 0.755" childclass="g1">
      <camera name="cam_default" pos="2 3 0.8" mode="trackcom" xyaxes="-1 0.5 0 -0.2 -0.2 1" />
      <inertial pos="0 0 -0.07605" quat="1 0 -0.000405289 0" mass="2.86" diaginertia="0.0079143 0.0069837 0.0059404" />
      <freejoint name="floating_base_joint" />
      <geom name="pelvis_capsule" type="capsule" size="0.05108 0.03636" pos="-2e-05 0 -0.0672" quat="0.70714 -0.00127 -0.00126 0.70707" />
      <body name="left_hip_pitch_link" pos="0 0.06445 -0.1027" quat="0.984807 0 -0.17365 0">
        <inertial pos="0.001962 0.049392 -0.000941" quat="0.420735 0.907025 -0.0155675 -0.00670646" mass="1.299" diaginertia="0.00138785 0.000955478 0.00086947" />
        <joint name="left_hip_pitch_joint" axis="0 1 0" range="-2.35 3.05" />
        <geom name="left_hip_pitch_link_capsule" type="capsule" size="0.03272 0.02605" pos="0.00055 0.05011 -0.00085" quat="0.54064 0.84084 -0.02074 -0.01645" material="black" />
        <body name="left_hip_roll_link" pos="0 0.0523 0">
          <inertial pos="0.024757 -0.001036 -0.086323" quat="0.977498 -0.00692636 0.210181 0.0165269" mass="1.446" diaginertia="0.00244106 0.00230425 0.00142899" />
          <joint name="left_hip_roll_joint" axis="1 0 0" range="-0.26 2.53" />
          <geom name="left_hip_roll_link_capsule" type="capsule" size="0.03769 0.05368" pos="0.03246 -0.00101 -0.06782" quat="0.98647 -0.00528 0.16371 0.00722" />
          <body name="left_hip_yaw_link" pos="0.01966 -0.0012139 -0.1241">
            <inertial pos="-0.053554 -0.011477 -0.14067" quat="0.645099 0.15885 0.202109 0.71956" mass="2.052" diaginertia="0.0114475 0.0107868 0.00214501" />
            <joint name="left_hip_yaw_joint" axis="0 0 1" range="-2.75 2.75" />
            <geom name="left_hip_yaw_link_capsule" type="capsule" size="0.03688 0.10585" pos="-0.03763 -0.00257 -0.11564" quat="0.66395 0.16865 0.18295 0.70517" />
            <body name="left_knee_link" pos="-0.078292 -0.0017335 -0.177225" quat="0.967714 0 0.252052 0">
              <inertial pos="0.005505 0.006534 -0.116629" quat="0.799234 -0.0128894 0.0354278 0.599836" mass="2.252" diaginertia="0.0127418 0.0124382 0.00192524" />
              <joint name="left_knee_joint" axis="0 1 0" range="-0.33489 2.5449" />
              <geom name="left_knee_link_cylinder" type="cylinder" size="0.015 0.075" pos="0.007 0.005 -0.15" />
              <body name="left_ankle_pitch_link" pos="0 0.0040687 -0.30007" quat="0.99678 0 -0.0801788 0">
                <inertial pos="-0.007269 0 0.011137" quat="0.603053 0.369225 0.369225 0.603053" mass="0.074" diaginertia="1.89e-05 1.40805e-05 6.9195e-06" />
                <joint name="left_ankle_pitch_joint" axis="0 1 0" range="-0.68 0.73" />
                <geom name="left_ankle_pitch_link_capsule" type="capsule" size="0.00939 0.01358" pos="-0.00411 0 -0.00857" quat="0.67666 0.2052 0.20525 0.67668" />
                <body name="left_ankle_roll_link" pos="0 0 -0.017558">
                  <site name="left_foot" pos="0 0 0" />
                  <inertial pos="0.024762 2e-05 -0.012526" quat="0.000771333 0.734476 0.000921291 0.678634" mass="0.391" diaginertia="0.00110394 0.0010657 0.000149255" />
                  <joint name="left_ankle_roll_joint" axis="1 0 0" range="-0.2618 0.2618" />
                  <geom name="left_foot_sphere_1" pos="-0.06 0.02 -0.03" class="foot" />
                  <geom name="left_foot_sphere_2" pos="-0.06 -0.02 -0.03" class="foot" />
                  <geom name="left_foot_sphere_3" pos="0.13 0.02 -0.03" class="foot" />
                  <geom name="left_foot_sphere_4" pos="0.13 -0.02 -0.03" class="foot" />
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right_hip_pitch_link" pos="0 -0.06445 -0.1027" quat="0.984807 0 -0.17365 0">
        <inertial pos="0.001962 -0.049392 -0.000941" quat="0.907025 0.420735 0.00670646 0.0155675" mass="1.299" diaginertia="0.00138785 0.000955478 0.00086947" />
        <joint name="right_hip_pitch_joint" axis="0 1 0" range="-2.35 3.05" />
        <geom name="right_hip_pitch_link_capsule" type="capsule" size="0.03272 0.02605" pos="0.00055 -0.05011 -0.00085" quat="0.84082 0.54067 0.01645 0.02074" material="black" />
        <body name="right_hip_roll_link" pos="0 -0.0523 0">
          <inertial pos="0.024757 0.001036 -0.086323" quat="0.977498 0.00692636 0.210181 -0.0165269" mass="1.446" diaginertia="0.00244106 0.00230425 0.00142899" />
          <joint name="right_hip_roll_joint" axis="1 0 0" range="-2.53 0.26" />
          <geom name="right_hip_roll_link_capsule" type="capsule" size="0.03769 0.05368" pos="0.03246 0.00101 -0.06782" quat="0.98647 0.00528 0.1637 -0.00697" />
          <body name="right_hip_yaw_link" pos="0.01966 0.0012139 -0.1241">
            <inertial pos="-0.053554 0.011477 -0.14067" quat="0.71956 0.202109 0.15885 0.645099" mass="2.052" diaginertia="0.0114475 0.0107868 0.00214501" />
            <joint name="right_hip_yaw_joint" axis="0 0 1" range="-2.75 2.75" />
            <geom name="right_hip_yaw_link_capsule" type="capsule" size="0.03688 0.10585" pos="-0.03763 0.00256 -0.11565" quat="0.7051 0.183 0.16862 0.66401" />
            <body name="right_knee_link" pos="-0.078292 0.0017335 -0.177225" quat="0.967714 0 0.252052 0">
              <inertial pos="0.005505 -0.006534 -0.116629" quat="0.599836 0.0354278 -0.0128894 0.799234" mass="2.252" diaginertia="0.0127418 0.0124382 0.00192524" />
              <joint name="right_knee_joint" axis="0 1 0" range="-0.33489 2.5449" />
              <geom name="right_knee_link_cylinder" type="cylinder" size="0.015 0.075" pos="0.007 -0.005 -0.15" />
              <body name="right_ankle_pitch_link" pos="0 -0.0040687 -0.30007" quat="0.99678 0 -0.0801788 0">
                <inertial pos="-0.007269 0 0.011137" quat="0.603053 0.369225 0.369225 0.603053" mass="0.074" diaginertia="1.89e-05 1.40805e-05 6.9195e-06" />
                <joint name="right_ankle_pitch_joint" axis="0 1 0" range="-0.68 0.73" />
                <geom name="right_ankle_pitch_link_capsule" type="capsule" size="0.00939 0.01358" pos="-0.0041 0 -0.00858" quat="0.67666 0.20523 0.20514 0.6767" />
                <body name="right_ankle_roll_link" pos="0 0 -0.017558">
                  <site name="right_foot" pos="0 0 0" />
                  <inertial pos="0.024762 -2e-05 -0.012526" quat="-0.000771333 0.734476 -0.000921291 0.678634" mass="0.391" diaginertia="0.00110394 0.0010657 0.000149255" />
                  <joint name="right_ankle_roll_joint" axis="1 0 0" range="-0.2618 0.2618" />
                  <geom name="right_foot_sphere_1" pos="-0.06 0.02 -0.03" class="foot" />
                  <geom name="right_foot_sphere_2" pos="-0.06 -0.02 -0.03" class="foot" />
                  <geom name="right_foot_sphere_3" pos="0.13 0.02 -0.03" class="foot" />
                  <geom name="right_foot_sphere_4" pos="0.13 -0.02 -0.03" class="foot" />
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="torso_link">
        <inertial pos="0.00187791 0.00229457 0.208747" quat="0.999957 0.00624375 -0.00636707 -0.0026338" mass="7.52036" diaginertia="0.12848 0.111753 0.0350394" />
        <site name="imu" pos="-0.04233868314 0.00166 0.152067" />
        <site name="head" pos="0 0 0.5" />
        <joint name="torso_joint" axis="0 0 1" range="-2.618 2.618" />
        <geom name="torso_link_capsule" type="capsule" size="0.08725 0.1021" pos="-0.00172 7e-05 0.14779" quat="0.99995 1e-05 -0.00984 -0.00032" class="robot_arm" />
        <geom name="head_link_capsule" type="capsule" size="0.05063 0.0707" pos="0.00159 8e-05 0.41264" quat="0.99938 0.0001 0.0352 0" class="robot_arm" material="black" />
        <geom name="logo_link_capsule" type="capsule" size="0.04017 0.0843" pos="-0.00463 4e-05 0.24242" quat="0.01276 0.66023 -0.013 0.75084" class="robot_arm" material="black" />
        <body name="left_shoulder_pitch_link" pos="-0.0025 0.10396 0.25928" quat="0.990268 0.139172 0 0">
          <inertial pos="-0.001431 0.048811 0.001304" quat="0.786417 0.588396 -0.180543 0.0523639" mass="0.713" diaginertia="0.000466421 0.000440181 0.000410999" />
          <joint name="left_shoulder_pitch_joint" axis="0 1 0" range="-2.9671 2.7925" />
          <geom name="left_shoulder_pitch_link_capsule" type="capsule" size="0.03153 0.02222" pos="-0.0035 0.04653 0.00408" quat="0.91126 0.40565 -0.02039 0.0681" class="robot_arm" />
          <body name="left_shoulder_roll_link" pos="0 0.052 0" quat="0.990268 -0.139172 0 0">
            <inertial pos="-0.003415 0.006955 -0.064598" quat="0.70683 0.0105364 0.00575207 0.707282" mass="0.642" diaginertia="0.000683514 0.000616029 0.000372857" />
            <joint name="left_shoulder_roll_joint" axis="1 0 0" range="-1.5882 2.2515" />
            <geom name="left_shoulder_roll_link_capsule" type="capsule" size="0.03 0.015" pos="-0.004 0.006 -0.053" class="robot_arm" />
            <body name="left_shoulder_yaw_link" pos="-0.00354 0.0062424 -0.1032">
              <inertial pos="0.000375 -0.00444 -0.072374" quat="0.903834 -0.0374183 0.00985482 0.42613" mass="0.713" diaginertia="0.000977874 0.000964661 0.000379065" />
              <joint name="left_shoulder_yaw_joint" axis="0 0 1" range="-2.618 2.618" />
              <geom name="left_shoulder_yaw_link_capsule" type="capsule" size="0.02778 0.0569" pos="0.00018 -0.0013 -0.02992" quat="0.8021 -0.03011 0.01837 0.59614" class="robot_arm" />
              <body name="left_elbow_pitch_link" pos="0 0.00189 -0.0855">
                <inertial pos="0.064497 0.002873 0" quat="0.582347 0.582495 0.400893 0.401069" mass="0.601" diaginertia="0.00049549 0.0004712 0.00025371" />
                <joint name="left_elbow_pitch_joint" axis="0 1 0" range="-0.2268 3.4208" />
                <geom name="left_elbow_pitch_link_capsule" type="capsule" size="0.02507 0.04057" pos="0.05086 0.00661 0" quat="0.57578 0.57562 0.41067 0.41048" class="robot_arm" />
                <body name="left_elbow_roll_link" pos="0.1 0 0">
                  <inertial pos="0.133814 0.00147121 0.000265832" quat="0.496781 0.497877 0.498782 0.506502" mass="0.50826" diaginertia="0.00239763 0.00226639 0.000285577" />
                  <joint name="left_elbow_roll_joint" axis="1 0 0" range="-2.0943 2.0943" />
                  <geom name="left_elbow_roll_link_capsule" type="capsule" size="0.02238 0.04447" pos="0.05092 -0.00051 0.00079" quat="0.4485 0.51897 0.46671 0.55829" class="robot_arm" />
                  <geom name="left_palm_link_capsule" type="capsule" size="0.02549 0.02553" pos="0.1666 0.0014 -8e-05" quat="0.48012 0.49796 0.52025 0.50086" class="robot_hand" />
                  <site name="left_hand" pos="0.12 0 0" rgba="0 1 0 1" size="0.01" />
                  <body name="left_zero_link" pos="0.17 0 0">
                    <inertial pos="-0.0260466 -0.00877511 1.08605e-05" quat="0.59241 0.381376 -0.592953 0.389884" mass="0.0509893" diaginertia="8.68047e-06 7.23365e-06 4.58058e-06" />
                    <joint name="left_zero_joint" axis="0 1 0" range="-0.523598 0.523598" />
                    <body name="left_one_link" pos="-0.026525 -0.0188 -5e-05">
                      <inertial pos="-0.00181538 -0.0327057 -0.000185871" quat="0.701646 0.698199 0.0817825 -0.116289" mass="0.047762" diaginertia="8.03051e-06 7.8455e-06 3.65282e-06" />
                      <joint name="left_one_joint" axis="0 0 1" range="-1 1.2" />
                      <geom name="left_one_link_box" type="box" size="0.01 0.015 0.01" pos="-0.001 -0.032 0" class="robot_hand" />
                      <body name="left_two_link" pos="0 -0.0431 0">
                        <inertial pos="-0.00135257 -0.0237591 -0.000119669" quat="0.717995 0.695316 -0.0180122 -0.0263741" mass="0.0138584" diaginertia="2.55338e-06 2.04399e-06 9.3995e-07" />
                        <joint name="left_two_joint" axis="0 0 1" range="0 1.84" />
                        <geom name="left_two_link_capsule" type="capsule" size="0.00886 0.01569" pos="-0.00069 -0.01843 0.00028" quat="0.68791 0.72509 -0.02565 -0.01921" class="robot_hand" />
                      </body>
                    </body>
                  </body>
                  <body name="left_three_link" pos="0.205 0.004 0.02395">
                    <inertial pos="0.0362561 -0.0015725 0.000269899" quat="0.540443 0.459072 0.5397 0.45376" mass="0.0488469" diaginertia="8.91742e-06 8.64873e-06 3.8319e-06" />
                    <joint name="left_three_joint" axis="0 0 1" range="-1.84 0.3" />
                    <geom name="left_three_link_capsule" type="capsule" size="0.01083 0.01966" pos="0.03068 -0.00121 0.00078" quat="0.52123 0.48906 0.51485 0.47337" class="robot_hand" />
                    <body name="left_four_link" pos="0.0471 -0.0036 0">
                      <inertial pos="0.0237591 0.00135257 0.000119669" quat="0.478926 0.48905 0.526348 0.504399" mass="0.0138584" diaginertia="2.55338e-06 2.04399e-06 9.3995e-07" />
                      <joint name="left_four_joint" axis="0 0 1" range="-1.84 0" />
                      <geom name="left_four_link_capsule" type="capsule" size="0.00886 0.01569" pos="0.01843 0.00069 -0.00028" quat="0.49458 0.47284 0.50001 0.53086" class="robot_hand" />
                    </body>
                  </body>
                  <body name="left_five_link" pos="0.205 0.004 -0.02395">
                    <inertial pos="0.0362561 -0.0015725 0.000269899" quat="0.540443 0.459072 0.5397 0.45376" mass="0.0488469" diaginertia="8.91742e-06 8.64873e-06 3.8319e-06" />
                    <joint name="left_five_joint" axis="0 0 1" range="-1.84 0.3" />
                    <geom name="left_five_link_capsule" type="capsule" size="0.01083 0.01966" pos="0.03068 -0.00121 0.00078" quat="0.52123 0.48906 0.51485 0.47337" class="robot_hand" />
                    <body name="left_six_link" pos="0.0471 -0.0036 0">
                      <inertial pos="0.0237591 0.00135257 0.000119669" quat="0.478926 0.48905 0.526348 0.504399" mass="0.0138584" diaginertia="2.55338e-06 2.04399e-06 9.3995e-07" />
                      <joint name="left_six_joint" axis="0 0 1" range="-1.84 0" />
                      <geom name="left_six_link_capsule" type="capsule" size="0.00886 0.01569" pos="0.01843 0.00069 -0.00028" quat="0.49458 0.47284 0.50001 0.53086" class="robot_hand" />
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
        <body name="right_shoulder_pitch_link" pos="-0.0025 -0.10396 0.25928" quat="0.990268 -0.139172 0 0">
          <inertial pos="-0.001431 -0.048811 0.001304" quat="0.588396 0.786417 -0.0523639 0.180543" mass="0.713" diaginertia="0.000466421 0.000440181 0.000410999" />
          <joint name="right_shoulder_pitch_joint" axis="0 1 0" range="-2.9671 2.7925" />
          <geom name="right_shoulder_pitch_link_capsule" type="capsule" size="0.03153 0.02222" pos="-0.0035 -0.04653 0.00408" quat="0.40577 0.91122 -0.068 0.02025" class="robot_arm" />
          <body name="right_shoulder_roll_link" pos="0 -0.052 0" quat="0.990268 0.139172 0 0">
            <inertial pos="-0.003415 -0.006955 -0.064598" quat="0.707282 0.00575207 0.0105364 0.70683" mass="0.642" diaginertia="0.000683514 0.000616029 0.000372857" />
            <joint name="right_shoulder_roll_joint" axis="1 0 0" range="-2.2515 1.5882" />
            <geom name="right_shoulder_roll_link_capsule" type="capsule" size="0.03 0.015" pos="-0.004 -0.006 -0.053" class="robot_arm" />
            <body name="right_shoulder_yaw_link" pos="-0.00354 -0.0062424 -0.1032">
              <inertial pos="0.000375 0.00444 -0.072374" quat="0.42613 0.00985482 -0.0374183 0.903834" mass="0.713" diaginertia="0.000977874 0.000964661 0.000379065" />
              <joint name="right_shoulder_yaw_joint" axis="0 0 1" range="-2.618 2.618" />
              <geom name="right_shoulder_yaw_link_capsule" type="capsule" size="0.02778 0.0569" pos="0.00018 0.00131 -0.02992" quat="0.59606 0.01837 -0.03013 0.80216" class="robot_arm" />
              <body name="right_elbow_pitch_link" pos="0 -0.00189 -0.0855">
                <inertial pos="0.064497 -0.002873 0" quat="0.401069 0.400893 0.582495 0.582347" mass="0.601" diaginertia="0.00049549 0.0004712 0.00025371" />
                <joint name="right_elbow_pitch_joint" axis="0 1 0" range="-0.2268 3.4208" />
                <geom name="right_elbow_pitch_link_capsule" type="capsule" size="0.02507 0.04057" pos="0.05086 -0.00661 0" quat="0.41042 0.41073 0.57557 0.57583" class="robot_arm" />
                <body name="right_elbow_roll_link" pos="0.1 0 0">
                  <inertial pos="0.133814 -0.00147121 0.000265832" quat="0.506502 0.498782 0.497877 0.496781" mass="0.50826" diaginertia="0.00239763 0.00226639 0.000285577" />
                  <joint name="right_elbow_roll_joint" axis="1 0 0" range="-2.0943 2.0943" />
                  <geom name="right_elbow_roll_link_capsule" type="capsule" size="0.02238 0.04447" pos="0.05092 0.00051 0.00079" quat="0.55853 0.46642 0.51928 0.44816" class="robot_arm" />
                  <geom name="right_palm_link_capsule" type="capsule" size="0.02549 0.02553" pos="0.1666 -0.0014 -8e-05" quat="0.5007 0.5204 0.49811 0.47997" class="robot_hand" />
                  <site name="right_hand" pos="0.12 0 0" rgba="0 1 0 1" size="0.01" />
                  <body name="right_zero_link" pos="0.17 0 0">
                    <inertial pos="-0.0260466 0.00877511 1.08605e-05" quat="0.381376 0.59241 -0.389884 0.592953" mass="0.0509893" diaginertia="8.68047e-06 7.23365e-06 4.58058e-06" />
                    <joint name="right_zero_joint" axis="0 1 0" range="-0.523598 0.523598" />
                    <body name="right_one_link" pos="-0.026525 0.0188 -5e-05">
                      <inertial pos="-0.00181538 0.0327057 -0.000185871" quat="0.698199 0.701646 0.116289 -0.0817825" mass="0.047762" diaginertia="8.03051e-06 7.8455e-06 3.65282e-06" />
                      <joint name="right_one_joint" axis="0 0 1" range="-1.2 1" />
                      <geom name="right_one_link_box" type="box" size="0.01 0.015 0.01" pos="-0.001 0.032 0" class="robot_hand" />
                      <body name="right_two_link" pos="0 0.0431 0">
                        <inertial pos="-0.00135257 0.0237591 -0.000119669" quat="0.695316 0.717995 0.0263741 0.0180122" mass="0.0138584" diaginertia="2.55338e-06 2.04399e-06 9.3995e-07" />
                        <joint name="right_two_joint" axis="0 0 1" range="-1.84 0" />
                        <geom name="right_two_link_capsule" type="capsule" size="0.00886 0.01569" pos="-0.00069 0.01843 0.00028" quat="0.72509 0.6879 0.01921 0.02565" class="robot_hand" />
                      </body>
                    </body>
                  </body>
                  <body name="right_three_link" pos="0.205 -0.004 0.02395">
                    <inertial pos="0.0362561 0.0015725 0.000269899" quat="0.45376 0.5397 0.459072 0.540443" mass="0.0488469" diaginertia="8.91742e-06 8.64873e-06 3.8319e-06" />
                    <joint name="right_three_joint" axis="0 0 1" range="-0.3 1.84" />
                    <geom name="right_three_link_capsule" type="capsule" size="0.01083 0.01966" pos="0.03068 0.00121 -0.00078" quat="0.51485 0.47337 0.52123 0.48906" class="robot_hand" />
                    <body name="right_four_link" pos="0.0471 0.0036 0">
                      <inertial pos="0.0237591 -0.00135257 0.000119669" quat="0.504399 0.526348 0.48905 0.478926" mass="0.0138584" diaginertia="2.55338e-06 2.04399e-06 9.3995e-07" />
                      <joint name="right_four_joint" axis="0 0 1" range="0 1.84" />
                      <geom name="right_four_link_capsule" type="capsule" size="0.00887 0.01567" pos="0.01839 -0.00071 -0.00025" quat="0.52857 0.50159 0.47275 0.49551" class="robot_hand" />
                    </body>
                  </body>
                  <body name="right_five_link" pos="0.205 -0.004 -0.02395">
                    <inertial pos="0.0362561 0.0015725 0.000269899" quat="0.45376 0.5397 0.459072 0.540443" mass="0.0488469" diaginertia="8.91742e-06 8.64873e-06 3.8319e-06" />
                    <joint name="right_five_joint" axis="0 0 1" range="-0.3 1.84" />
                    <geom name="right_five_link_capsule" type="capsule" size="0.01083 0.01966" pos="0.03068 0.00121 -0.00078" quat="0.51485 0.47337 0.52123 0.48906" class="robot_hand" />
                    <body name="right_six_link" pos="0.0471 0.0036 0">
                      <inertial pos="0.0237591 -0.00135257 0.000119669" quat="0.504399 0.526348 0.48905 0.478926" mass="0.0138584" diaginertia="2.55338e-06 2.04399e-06 9.3995e-07" />
                      <joint name="right_six_joint" axis="0 0 1" range="0 1.84" />
                      <geom name="right_six_link_capsule" type="capsule" size="0.00887 0.01567" pos="0.01839 -0.00071 -0.00025" quat="0.52857 0.50159 0.47275 0.49551" class="robot_hand" />
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="window" pos="1 0 0">
      <!-- static body: explicit inertial = what MuJoCo computes for the reference geoms (incl. the dropped visual frame duplicates at density 0.001) -->
      <inertial pos="0.0 0.0 0.8009392104517211" quat="0.707106781186548 0.707106781186548 0.0 0.0" mass="756.0005839999999" diaginertia="515.5444602992911 262.91020075333336 255.7342623592911" />
      <geom name="window_base" pos="0 0 0.35" size="0.1 1 0.35" class="window_frame" />
      <geom name="window_bottom_column_1" pos="0 -0.975 1.1" size="0.1 0.025 0.4" class="window_frame" />
      <geom name="window_bottom_column_2" pos="0 -0.325 1.1" size="0.1 0.025 0.4" class="window_frame" />
      <geom name="window_bottom_column_3" pos="0 0.325 1.1" size="0.1 0.025 0.4" class="window_frame" />
      <geom name="window_bottom_column_4" pos="0 0.975 1.1" size="0.1 0.025 0.4" class="window_frame" />
      <geom name="window_middle_base" pos="0 0 1.5125" size="0.1 1 0.025" class="window_frame" />
      <geom name="window_top_column_1" pos="0 -0.975 1.7125" size="0.1 0.025 0.2" class="window_frame" />
      <geom name="window_top_column_2" pos="0 -0.325 1.7125" size="0.1 0.025 0.2" class="window_frame" />
      <geom name="window_top_column_3" pos="0 0.325 1.7125" size="0.1 0.025 0.2" class="window_frame" />
      <geom name="window_top_column_4" pos="0 0.975 1.7125" size="0.1 0.025 0.2" class="window_frame" />
      <geom name="window_top_base" pos="0 0 1.915" size="0.1 1 0.025" class="window_frame" />
      <geom name="window_bottom_pane_1" type="box" pos="0 -0.65 1.1" size="0.05 0.3 0.4" rgba="0.2 0.95 0.95 0.3" class="visual" />
      <geom name="window_bottom_pane_2" type="box" pos="0 0 1.1" size="0.05 0.3 0.4" rgba="0.2 0.95 0.95 0.3" class="visual" />
      <geom name="window_bottom_pane_3" type="box" pos="0 0.65 1.1" size="0.05 0.3 0.4" rgba="0.2 0.95 0.95 0.3" class="visual" />
      <geom name="window_top_pane_1" type="box" pos="0 -0.65 1.7125" size="0.05 0.3 0.2" rgba="0.2 0.95 0.95 0.3" class="visual" />
      <geom name="window_top_pane_2" type="box" pos="0 0 1.7125" size="0.05 0.3 0.2" rgba="0.2 0.95 0.95 0.3" class="visual" />
      <geom name="window_top_pane_3" type="box" pos="0 0.65 1.7125" size="0.05 0.3 0.2" rgba="0.2 0.95 0.95 0.3" class="visual" />
      <geom name="window_pane_collision" type="box" pos="0 0 0.97" size="0.05 1 0.97" class="window_pane" />
    </body>
    <body name="window_wiping_tool" pos="0.45 0 1.2">
      <freejoint name="free_window_wiping_tool" />
      <!-- explicit inertial = MuJoCo's value for the reference body (collision cylinder r=0.02 hl=0.5 at density 1000 + visual cylinder at density 0.001) -->
      <inertial pos="0.0 0.0 0.02" quat="0.707106781186548 0.707106781186548 0.0 0.0" mass="1.256638318072979" diaginertia="0.10484552367122221 0.10484552367122221 0.00025132766361459576" />
      <!-- reference: cylinder size 0.02 0.5; capsule keeps the total length 1.0 (MJX has no cylinder-box collision) -->
      <geom name="window_wiping_tool_capsule" type="capsule" pos="0 0 0.02" size="0.02 0.48" zaxis="0 1 0" group="1" material="steel_cover" class="tool" />
      <body name="window_wiper_sphere" pos="0 0.5 0.02">
        <joint type="ball" range="0 1.4" />
        <!-- all four reference geoms kept (inertia from their densities, unchanged) -->
        <geom type="sphere" pos="0 0 0" size="0.03" material="steel_cover" class="visual" />
        <geom type="box" pos="0 0.03 0.02" size="0.1 0.01 0.05" class="visual" />
        <geom name="window_wiper_sphere_collision" type="sphere" pos="0 0 0" size="0.03" class="tool" />
        <geom type="box" name="window_wipe_collision" pos="0 0.03 0.02" size="0.1 0.01 0.05" class="tool" />
        <site name="wipe_contact_site_a" pos="0.1 0.04 0.07" />
        <site name="wipe_contact_site_b" pos="-0.1 0.04 0.07" />
        <site name="wipe_contact_site_c" pos="0.1 0.04 -0.03" />
        <site name="wipe_contact_site_d" pos="-0.1 0.04 -0.03" />
        <site name="wipe_contact_site_e" pos="0 0.04 0.02" />
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor class="g1" name="left_hip_pitch_joint" joint="left_hip_pitch_joint" ctrlrange="-88 88" />
    <motor class="g1" name="left_hip_roll_joint" joint="left_hip_roll_joint" ctrlrange="-88 88" />
    <motor class="g1" name="left_hip_yaw_joint" joint="left_hip_yaw_joint" ctrlrange="-88 88" />
    <motor class="g1" name="left_knee_joint" joint="left_knee_joint" ctrlrange="-139 139" />
    <motor class="g1" name="left_ankle_pitch_joint" joint="left_ankle_pitch_joint" ctrlrange="-40 40" />
    <motor class="g1" name="left_ankle_roll_joint" joint="left_ankle_roll_joint" ctrlrange="-40 40" />
    <motor class="g1" name="right_hip_pitch_joint" joint="right_hip_pitch_joint" ctrlrange="-88 88" />
    <motor class="g1" name="right_hip_roll_joint" joint="right_hip_roll_joint" ctrlrange="-88 88" />
    <motor class="g1" name="right_hip_yaw_joint" joint="right_hip_yaw_joint" ctrlrange="-88 88" />
    <motor class="g1" name="right_knee_joint" joint="right_knee_joint" ctrlrange="-139 139" />
    <motor class="g1" name="right_ankle_pitch_joint" joint="right_ankle_pitch_joint" ctrlrange="-40 40" />
    <motor class="g1" name="right_ankle_roll_joint" joint="right_ankle_roll_joint" ctrlrange="-40 40" />
    <motor class="g1" name="torso_joint" joint="torso_joint" ctrlrange="-88 88" />
    <motor class="arm_joint" name="left_shoulder_pitch_joint" joint="left_shoulder_pitch_joint" />
    <motor class="arm_joint" name="left_shoulder_roll_joint" joint="left_shoulder_roll_joint" />
    <motor class="arm_joint" name="left_shoulder_yaw_joint" joint="left_shoulder_yaw_joint" />
    <motor class="arm_joint" name="left_elbow_pitch_joint" joint="left_elbow_pitch_joint" />
    <motor class="arm_joint" name="left_elbow_roll_joint" joint="left_elbow_roll_joint" />
    <motor class="arm_joint" name="right_shoulder_pitch_joint" joint="right_shoulder_pitch_joint" />
    <motor class="arm_joint" name="right_shoulder_roll_joint" joint="right_shoulder_roll_joint" />
    <motor class="arm_joint" name="right_shoulder_yaw_joint" joint="right_shoulder_yaw_joint" />
    <motor class="arm_joint" name="right_elbow_pitch_joint" joint="right_elbow_pitch_joint" />
    <motor class="arm_joint" name="right_elbow_roll_joint" joint="right_elbow_roll_joint" />
    <motor class="hand_joint" name="left_zero_joint" joint="left_zero_joint" />
    <motor class="hand_joint" name="left_one_joint" joint="left_one_joint" />
    <motor class="hand_joint" name="left_two_joint" joint="left_two_joint" />
    <motor class="hand_joint" name="left_three_joint" joint="left_three_joint" />
    <motor class="hand_joint" name="left_four_joint" joint="left_four_joint" />
    <motor class="hand_joint" name="left_five_joint" joint="left_five_joint" />
    <motor class="hand_joint" name="left_six_joint" joint="left_six_joint" />
    <motor class="hand_joint" name="right_zero_joint" joint="right_zero_joint" />
    <motor class="hand_joint" name="right_one_joint" joint="right_one_joint" />
    <motor class="hand_joint" name="right_two_joint" joint="right_two_joint" />
    <motor class="hand_joint" name="right_three_joint" joint="right_three_joint" />
    <motor class="hand_joint" name="right_four_joint" joint="right_four_joint" />
    <motor class="hand_joint" name="right_five_joint" joint="right_five_joint" />
    <motor class="hand_joint" name="right_six_joint" joint="right_six_joint" />
  </actuator>
  <sensor>
    <subtreelinvel name="window_wiping_tool_subtreelinvel" body="window_wiping_tool" />
  </sensor>
  <keyframe>
    <key name="qpos0" qpos="
      0 0 0.75
      1 0 0 0
      0 0 0 0 0 0
      0 0 0 0 0 0
      0
      0 0 0 0 -1.57
      0 0 0 0 0 0 0
      0 0 0 0 1.57
      0 0 0 0 0 0 0
      0.3 0 0.855 0 0 0 0
      0 0 0 0
    " />
  </keyframe>
</mujoco>
