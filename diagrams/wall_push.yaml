# Wall push (paper Sec. IV-B, Fig. 8, 9), on Drake point contact with SAP.
# The tool tip starts 5 cm in front of a rigid wall (face at x = 0.45 m, normal -x_W).
# The position reference moves 0.12 m past the wall face between 1 s and 2 s
# (steady force K * 0.12 = 3.0 N, comfortably inside the 5.4 N push capacity at level
# attitude, see `apc capacity`) and 0.20 m past it between 12 s and 13 s
# (5.0 N, close to the capacity).  Impedance: mbar = m, K = 25 N/m, zeta = 1.
# Variants: --set 'controller: sota' and, for the baseline with the lowered attitude
# weight, --set '{controller: sota, nmpc: {weight_attitude: 500.0}}'.
name: wall_push
controller: pac
impedance:
  mass: [2.8, 2.8, 2.8]
  damping: [16.733, 16.733, 16.733]
  stiffness: [25.0, 25.0, 25.0]
reference:
  waypoints:
    - [1.0, 0.40, 0.0, 1.0]
    - [2.0, 0.57, 0.0, 1.0]
    - [12.0, 0.57, 0.0, 1.0]
    - [13.0, 0.65, 0.0, 1.0]
wall:
  enabled: true
  face_x: 0.45
estimation: true
simulation:
  duration: 22.0
