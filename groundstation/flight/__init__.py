"""What flies: the ground-station node, the networks at inference, waypoints and the junction policy."""
