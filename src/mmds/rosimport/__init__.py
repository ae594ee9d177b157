"""Reading ROS 1 / ROS 2 bags and MCAP files: message types, decoders, inspection (`mmds import`)."""
