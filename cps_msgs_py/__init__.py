"""The contract of the cps_planner node suite: topic names, frame ids, QoS profiles and
numpy <-> message conversions. `grid` imports no rclpy; `qos` and the message helpers do."""
