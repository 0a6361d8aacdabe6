"""Planning, localisation and mapping cores: numpy/scipy/scikit-learn/shapely/networkx/open3d,
never rclpy. The nodes in cps_planner.nodes are thin wrappers over these modules."""
