# Default robot profile: the paper's differential-drive robot (Sec. V-A).
name: turtlebot
radius: 0.2          # m, collision disc
v_min: 0.0           # m/s
v_max: 0.5           # m/s
w_max: 1.5707963267948966   # rad/s (pi/2)
control_hz: 5.0      # Hz, one env step = 0.2 s
max_steps: 200       # steps before truncation
lidar:
  fov_deg: 270.0     # field of view, centred on the heading
  beams: 1080        # 0.25 deg resolution
  range: 30.0        # m; misses read this value
  mount: [0.0, 0.0, 0.2]   # x, y, z of the scanner in the robot frame, m
