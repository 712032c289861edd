"""Physics world: pymunk differential-drive bodies and their low-level motion control."""
