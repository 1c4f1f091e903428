"""ROS glue shared by the nodes: message conversion and parameter declarations."""
