"""Mission planning, MAVLink mission service and APF follower for fixed-wing formations."""
