%YAML:1.0
---
# TEMPLATE - replace with your camera's own calibration before flying.
# OpenCV FileStorage format, as written by cv2.FileStorage after cv2.calibrateCamera or
# cv2.fisheye.calibrate; a ROS camera_info YAML (camera_calibration) also loads.
# These numbers are the default 640x480 fisheye (about 147 deg horizontal field of view).
image_width: 640
image_height: 480
distortion_model: "equidistant"
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 250.0, 0.0, 319.5, 0.0, 250.0, 239.5, 0.0, 0.0, 1.0 ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 4
   dt: d
   data: [ 0.02, -0.005, 0.0, 0.0 ]
