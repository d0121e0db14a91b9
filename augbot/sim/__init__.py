"""The pymunk 2D simulator: a robot, its sensors and the room they are in."""
