//! Import of recordings (ROS1 bags, MCAP) into runs. OWNER: import engineer.
