# Wall push (paper Sec. IV-B, Fig. 8, 9), on Drake point contact with SAP.
# The tool tip starts 5 cm in front of a rigid wall (face at x = 0.45 m, normal -x_W).
# The position reference moves 0.12 m past the wall face between 1 s and 2 s and
# 0.20 m past it between 12 s and 13 s (as the paper: "moved into the wall between 1 s
# and 2 s and moved deeper at 12 s"; the depths are this package's choice).
#
# Impedance: the paper's free-flight base impedance, M = 2.8, D = K = 11.2 (apparent
# mass = robot mass, w_n = 2 rad/s, zeta = 1).  The paper gives none for the wall, and
# with the same impedance the wall result compares with the free-flight one.  The
# steady forces are then K * 0.12 = 1.34 N and K * 0.20 = 2.24 N, well inside the 5.4 N
# push capacity at level attitude (`apc capacity`).  A stiffer impedance (K = 25 N/m)
# hides most of the baseline's ringing (docs/results.md, the wall grid).
#
# Contact, actuators and sensors, each from what the tool and the robot are:
# - the tool tip is a 30 mm rubber-like sphere (models/hexarotor.sdf): point stiffness
#   2e4 N/m (Hertz for a 10 MPa rubber sphere of radius 15 mm on a rigid plane gives
#   2.8e4 N/m at the 1.34 N push, 2e4 at 0.5 N), relaxation time 2 ms on each side, which
#   gives a restitution of 0.57 at 0.2 m/s (tests/test_wall.py), that of hard rubber;
# - rotor_time_constant 30 ms: the thrust lags the command through motor + ESC (20-60 ms
#   for multirotors of this size; the paper's ref. [12] identifies it, not at hand);
# - control_delay 3 ms: a command acts when its solve is done, 2.19 ms on average for
#   the paper's PAC, rounded up to whole 1 ms plant steps;
# - sensors.ft.latency 1 ms: one 1 kHz sample of transmission from the FT sensor.
# Variants: --set 'controller: sota'; the paper's lowered attitude weight for the
# baseline: --set '{controller: sota, nmpc: {weight_attitude: 500.0}}'; hydroelastic
# contact: --set '{simulation: {plant: {contact_model: hydroelastic_with_fallback}}}'.
name: wall_push
controller: pac
impedance:
  mass: [2.8, 2.8, 2.8]
  damping: [11.2, 11.2, 11.2]
  stiffness: [11.2, 11.2, 11.2]
reference:
  waypoints:
    - [1.0, 0.40, 0.0, 1.0]
    - [2.0, 0.57, 0.0, 1.0]
    - [12.0, 0.57, 0.0, 1.0]
    - [13.0, 0.65, 0.0, 1.0]
wall:
  enabled: true
  face_x: 0.45
estimation: ukf
sensors:
  ft:
    latency: 0.001
simulation:
  duration: 22.0
  rotor_time_constant: 0.03
  control_delay: 0.003
