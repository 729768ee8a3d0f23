"""uscald: ultrasonic calibration of the joint offsets of robotic UT cells."""

__version__ = "0.1.0"
