"""rclpy nodes: thin layers over fivebar_packing.core."""
