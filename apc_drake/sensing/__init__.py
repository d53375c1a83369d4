"""Sensor models (IMU, motion capture, force/torque chain) and the UKF."""
