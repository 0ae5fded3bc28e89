parent: base
child: camera
translation:
- 1.2495615806622613
- -4.369838872545086e-05
- 0.7510903422895749
rotation_quat_wxyz:
- 0.25902020469868353
- -0.657981801076502
- -0.6579332968549501
- 0.25902173634571846
source: 'bidex_perception.calibration.calibrate_extrinsic on the sim''s calibration
  scene (RobotSim(None, board=BoardConfig()): 9x6 squares of 40 mm at (0.55, 0), yaw
  0, default 640x480 camera), one image'
report:
  n_corners: 40
  reprojection_rms_px: 0.0588
  reprojection_max_px: 0.1361
  translation_error_mm: 1.176
  rotation_error_deg: 0.0487
