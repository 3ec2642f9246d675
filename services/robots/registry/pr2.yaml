# Willow Garage PR2: a cross-embodiment target with a different morphology from the TIAGo++ source
# (holonomic base, 7-DoF arms with continuous forearm and wrist rolls, parallel grippers, stereo head,
# forearm cameras).
id: pr2
description: Willow Garage PR2 with two 7-DoF arms, parallel grippers, torso lift, pan-tilt stereo head, forearm cameras
urdf: pr2_description/urdf/pr2.urdf
# the grippers are drawn from their closure (arms.*.gripper); the tilting laser holds still
locked_joints: ["*_gripper_*", "laser_tilt_mount_joint"]
base:
  type: planar
  drive: holonomic  # four powered casters: it translates sideways and turns at once
  frame: base_footprint
  # the 0.668 m square base, plus margin
  footprint: [[0.34, 0.34], [-0.34, 0.34], [-0.34, -0.34], [0.34, -0.34]]
  max_linear_velocity: 0.5
  max_angular_velocity: 1.0
  max_linear_acceleration: 0.5
  max_angular_acceleration: 1.0
torso: [torso_lift_joint]
head: [head_pan_joint, head_tilt_joint]
arms:
  right:
    joints: [r_shoulder_pan_joint, r_shoulder_lift_joint, r_upper_arm_roll_joint, r_elbow_flex_joint,
             r_forearm_roll_joint, r_wrist_flex_joint, r_wrist_roll_joint]
    # r_gripper_tool_frame: x out of the palm between the fingertips, y the fingers' closing axis, z normal
    # to both; the TIAGo hand_grasping_frame's axes are the same (x out of the palm, z along the spread
    # fingers, the fingers curling toward +y), so a TIAGo contact (end effector relative to the object)
    # maps with identity (docs/robots.md, "Grasp frames")
    ee_frame: r_gripper_tool_frame
    wrist_link: r_wrist_roll_link
    elbow_link: r_elbow_flex_link
    gripper:
      # one closure drives all six finger joints (their URDF mimics, multiplier 1); closed: the fingertip
      # pads 66 mm apart, the width of the cola can (0 would close them to touching, through the can)
      joints: [r_gripper_l_finger_joint, r_gripper_r_finger_joint, r_gripper_l_finger_tip_joint,
               r_gripper_r_finger_tip_joint, r_gripper_l_parallel_root_joint, r_gripper_r_parallel_root_joint]
      open: [0.548, 0.548, 0.548, 0.548, 0.548, 0.548]
      closed: [0.37, 0.37, 0.37, 0.37, 0.37, 0.37]
    # the hand where TIAGo++ carries it (the same pose in the base frame), and a tuck that turns in a
    # 0.66 m disc instead of 0.84 m: scripts/robot_postures.py --robot pr2 --samples 6000
    carried_posture: [-1.587, -0.488, -1.168, -2.041, 1.025, -0.401, 1.139]
    navigation_posture: [-0.560, 1.136, -1.188, -1.887, 1.319, -1.421, 0.642]
    approach_axis: [1.0, 0.0, 0.0]
  left:
    joints: [l_shoulder_pan_joint, l_shoulder_lift_joint, l_upper_arm_roll_joint, l_elbow_flex_joint,
             l_forearm_roll_joint, l_wrist_flex_joint, l_wrist_roll_joint]
    ee_frame: l_gripper_tool_frame
    wrist_link: l_wrist_roll_link
    elbow_link: l_elbow_flex_link
    gripper:
      joints: [l_gripper_l_finger_joint, l_gripper_r_finger_joint, l_gripper_l_finger_tip_joint,
               l_gripper_r_finger_tip_joint, l_gripper_l_parallel_root_joint, l_gripper_r_parallel_root_joint]
      open: [0.548, 0.548, 0.548, 0.548, 0.548, 0.548]
      closed: [0.37, 0.37, 0.37, 0.37, 0.37, 0.37]
    carried_posture: [1.422, -0.025, 0.395, -2.149, 1.204, -0.804, 2.728]
    navigation_posture: [-0.196, 0.270, 2.731, -2.033, 0.584, -1.648, 2.042]
    approach_axis: [1.0, 0.0, 0.0]
head_camera: head
cameras:
  # the wide stereo pair's left optical frame (640 x 480, 90 deg)
  head:
    frame: wide_stereo_optical_frame
    width: 640
    height: 480
    hfov_deg: 90.0
  # the forearm cameras (the PR2's own "wrist" views), looking along the forearm at the gripper
  right_wrist:
    frame: r_forearm_cam_optical_frame
    width: 640
    height: 480
    hfov_deg: 90.0
    depth_min_m: 0.07
  left_wrist:
    frame: l_forearm_cam_optical_frame
    width: 640
    height: 480
    hfov_deg: 90.0
    depth_min_m: 0.07
neutral:
  torso_lift_joint: 0.15
  head_tilt_joint: 0.5
  r_gripper_l_finger_joint: 0.548
  r_gripper_r_finger_joint: 0.548
  r_gripper_l_finger_tip_joint: 0.548
  r_gripper_r_finger_tip_joint: 0.548
  r_gripper_l_parallel_root_joint: 0.548
  r_gripper_r_parallel_root_joint: 0.548
  l_gripper_l_finger_joint: 0.548
  l_gripper_r_finger_joint: 0.548
  l_gripper_l_finger_tip_joint: 0.548
  l_gripper_r_finger_tip_joint: 0.548
  l_gripper_l_parallel_root_joint: 0.548
  l_gripper_r_parallel_root_joint: 0.548
joint_velocity_scale: 1.0
joint_acceleration_limit: 2.0
