"""ROS-free numerics: points, kinematics, synthesis, GRA-C selection, crank profiles."""
