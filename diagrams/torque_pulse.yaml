# Torque pulse (the rotational analogue of the free-flight force pulse): hover, then a
# torque of 0.1 N m about each tool axis (E, aligned with the body axes) on the tool tip
# from t = 2 s to t = 7 s, with the rotational impedance on: Jbar = 0.5 kg m^2,
# D = K = 2 (w_n = 2 rad/s, critically damped), a 0.05 rad steady rotation per axis.
# No force: the tool tip holds its position while the body turns about it.  Swap the
# controller with --set 'controller: sota'; metric e_rot_rms_window (rad).
name: torque_pulse
controller: pac
impedance:
  rotational:
    enabled: true
    inertia: [0.5, 0.5, 0.5]
    damping: [2.0, 2.0, 2.0]
    stiffness: [2.0, 2.0, 2.0]
external_force:
  enabled: true
  force: [0.0, 0.0, 0.0]
  torque: [0.1, 0.1, 0.1]
  start: 2.0
  end: 7.0
estimation: ukf
simulation:
  duration: 9.0
