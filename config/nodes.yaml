# Parameters of synthesis_node and trajectory_node (ros2 run ... --ros-args --params-file).
# The /** prefix matches the nodes in any namespace (/fivebar by default, /cell2 and so on).
# Units: s, rad/s, rad/s^2, rad/s^3; write doubles with a decimal point (ROS types are strict).
/**/synthesis_node:
  ros__parameters:
    points_file: ""          # "" = config/desired_path.yaml (Table 2); or a .yaml/.csv path
    population: 100          # NSGA-II population (4..5000)
    generations: 100         # per stage (1..100000)
    seed: 1                  # runs repeat exactly
    cycle_s: 12.0            # whole double cycle P->M->P->N->P in s, or "auto" (shortest in the limits)
    dwell_p_s: 0.3           # cranks stopped at P for the grasp
    dwell_m_s: 0.2           # ... at M and N for the release
    dwell_n_s: 0.2
    max_velocity: 10.0       # caps besides config/servo.yaml's torque curve (config/packing_cell.yaml says why)
    max_acceleration: 150.0
    max_jerk: 15000.0
    state_dir: "/tmp/fivebar_packing"   # last good result (state.json), written atomically
/**/trajectory_node:
  ros__parameters:
    motor_rate_hz: 500       # setpoint rate (50..1000), read-only after start
    lookahead_s: 0.02        # look-ahead points in each message
    lookahead_stride: 1      # motor periods between look-ahead points
    max_velocity: 10.0       # refuse profiles beyond these; start/stop moves keep within them
    max_acceleration: 150.0
    max_jerk: 15000.0
    move_max_acceleration: 40.0  # start, stop and resume moves: planned without the load model, so at caps
    move_max_jerk: 5000.0        # where the servo has torque to spare anywhere on the path
    crate_rows: 2            # Table 1: 365 mm / 180 mm
    crate_layers: 5          # Table 1: 330 mm / 60 mm
    auto_start: true         # start cycling when a profile arrives (simulation); false on a real cell
    markers_rate_hz: 20      # /fivebar/markers (RViz: config/fivebar.rviz), Hz; 0 = none
    markers_frame: fivebar   # the markers' frame_id: the paper's XOY frame in m (mm / 1000)
