# ROS 2 in and out: msn-backend serve --run-dir runs/ros --ros2 configs/ros2-example.yaml
# Only the ros2 section is read for the bridge; the graph node keeps its own config (--config).
ros2:
  domain: 0
  namespace: /msn
  inputs:
    # A wheeled robot: odometry and a GNSS fix.
    - robot: r1
      odometry: /r1/odom
      prior: /r1/gnss/pose
      keyframe_translation_m: 0.5
      keyframe_rotation_deg: 15.0
    # An RGB-D camera (realsense2_camera's default topics), tracked by the backend's own tracker.
    - robot: cam
      image: /camera/camera/color/image_raw
      depth_image: /camera/camera/aligned_depth_to_color/image_raw
      camera_info: /camera/camera/color/camera_info
