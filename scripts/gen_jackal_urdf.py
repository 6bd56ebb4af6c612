# ruff: noqa: E501  (URDF XML lines)
"""Regenerate simulator/assets/jackal_clamp_{front,rear}.urdf (front: plate at back; rear: at front).

The two URDFs differ only in the side their clamp arm and plate sit on; this keeps them in step.
Run from the repository root: `python scripts/gen_jackal_urdf.py`.
"""

from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "simulator" / "assets"


def urdf(name: str, side: str) -> str:
    s = -1 if side == "back" else 1  # plate direction along x
    hx = s * (0.254 + 0.10)  # hinge x in base frame
    arm_x = s * (0.254 + 0.05)
    pc = s * 0.01  # plate centre in hinge frame
    return f'''<?xml version="1.0"?>
<!-- ugvedge {name}: Jackal-class differential-drive UGV (0.508 x 0.430 x 0.250 m, 17.0 kg in all)
     with a clamp plate on a passive vertical hinge (+-30 deg, damped) at its {side}.
     Frame: base_link at the chassis centre, 0.155 m above the floor; x forward, y left, z up.
     The four wheels are collision shapes of base_link: traction is applied by simulator/robot.py's
     drive model (per-side current-limited DC-motor force + tyre lateral grip), so their contact
     with the floor is frictionless by design (see simulator/robot.py). -->
<robot name="{name}">
  <material name="jackal_yellow"><color rgba="0.95 0.75 0.10 1"/></material>
  <material name="black"><color rgba="0.08 0.08 0.08 1"/></material>
  <material name="plate_grey"><color rgba="0.55 0.58 0.62 1"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="16.3"/>
      <inertia ixx="0.336" ixy="0" ixz="0" iyy="0.435" iyz="0" izz="0.602"/>
    </inertial>
    <visual><origin xyz="0 0 0"/><geometry><box size="0.508 0.29 0.19"/></geometry><material name="jackal_yellow"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><box size="0.508 0.29 0.19"/></geometry></collision>
    <visual><origin xyz="0.131 0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry><material name="black"/></visual>
    <collision><origin xyz="0.131 0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry></collision>
    <visual><origin xyz="0.131 -0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry><material name="black"/></visual>
    <collision><origin xyz="0.131 -0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry></collision>
    <visual><origin xyz="-0.131 0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry><material name="black"/></visual>
    <collision><origin xyz="-0.131 0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry></collision>
    <visual><origin xyz="-0.131 -0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry><material name="black"/></visual>
    <collision><origin xyz="-0.131 -0.185 -0.057" rpy="1.5708 0 0"/><geometry><cylinder radius="0.098" length="0.06"/></geometry></collision>
    <!-- clamp arm: 0.10 m bracket from the chassis to the hinge, so the plate (and box corner) clear the chassis at +-30 deg -->
    <visual><origin xyz="{arm_x:.3f} 0 0.065"/><geometry><box size="0.10 0.05 0.04"/></geometry><material name="black"/></visual>
    <collision><origin xyz="{arm_x:.3f} 0 0.065"/><geometry><box size="0.10 0.05 0.04"/></geometry></collision>
  </link>
  <link name="lidar_mount">
    <!-- VLP-16-sized puck on a 0.10 m mast (so it sees over the plate and the box: box top 0.37 m);
         its link frame is the LiDAR's optical centre, 0.386 m above the floor -->
    <inertial><origin xyz="0 0 -0.03"/><mass value="0.2"/><inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.00027"/></inertial>
    <visual><geometry><cylinder radius="0.0515" length="0.072"/></geometry><material name="black"/></visual>
    <collision><geometry><cylinder radius="0.0515" length="0.072"/></geometry></collision>
    <visual><origin xyz="0 0 -0.086"/><geometry><cylinder radius="0.02" length="0.10"/></geometry><material name="black"/></visual>
    <collision><origin xyz="0 0 -0.086"/><geometry><cylinder radius="0.02" length="0.10"/></geometry></collision>
  </link>
  <joint name="lidar_joint" type="fixed">
    <parent link="base_link"/><child link="lidar_mount"/>
    <origin xyz="0 0 0.231" rpy="0 0 0"/>
  </joint>
  <link name="plate">
    <!-- 0.02 x 0.30 x 0.28 m rubber-faced plate; its hinge axis lies on the plate's outer face -->
    <inertial><origin xyz="{pc:.3f} 0 0"/><mass value="0.5"/><inertia ixx="0.00702" ixy="0" ixz="0" iyy="0.00328" iyz="0" izz="0.00377"/></inertial>
    <visual><origin xyz="{pc:.3f} 0 0"/><geometry><box size="0.02 0.30 0.28"/></geometry><material name="plate_grey"/></visual>
    <collision><origin xyz="{pc:.3f} 0 0"/><geometry><box size="0.02 0.30 0.28"/></geometry></collision>
  </link>
  <joint name="plate_hinge" type="revolute">
    <parent link="base_link"/><child link="plate"/>
    <origin xyz="{hx:.3f} 0 0.065" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.5236" upper="0.5236" effort="0" velocity="10"/>
    <dynamics damping="1.0" friction="0.0"/>
  </joint>
</robot>
'''


if __name__ == "__main__":
    (OUT / "jackal_clamp_front.urdf").write_text(urdf("jackal_clamp_front", "back"))
    (OUT / "jackal_clamp_rear.urdf").write_text(urdf("jackal_clamp_rear", "front"))
