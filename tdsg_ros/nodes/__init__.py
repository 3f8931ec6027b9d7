"""The rclpy nodes (sim_bridge, planner, controller, recorder), their shared helpers, QoS, conversions."""
