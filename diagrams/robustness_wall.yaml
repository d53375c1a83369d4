# Robustness under model mismatch at the wall: the shipped wall push
# (diagrams/wall_push.yaml: base impedance, rotor lag, control and FT latency, the
# paper-like sensors) on a simulated robot and wall that differ from what both
# controllers assume.  Run a study with
#   apc montecarlo diagrams/robustness_wall.yaml --samples 30
# PAC and SoTA fly the same drawn robot against the same drawn wall with the same noise.
name: robustness_wall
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
  # the model's tip, written out so that the study can draw around it
  tip_stiffness: 2.0e4
  tip_relaxation_time: 0.002
estimation: ukf
sensors:
  ft:
    latency: 0.001
simulation:
  duration: 22.0
  rotor_time_constant: 0.03
  control_delay: 0.003
uncertainty:
  parameters:
    # The robot, as in diagrams/robustness.yaml (each range justified there): mass
    # +-10 %, inertia +-20 %, centre of mass 1 cm per axis, tool tip +-1 cm, thrust
    # coefficient +-5 %, mocap latency 0-10 ms.
    - {field: mismatch.mass_scale, distribution: uniform, low: -0.1, high: 0.1, relative: true}
    - {field: mismatch.inertia_scale, distribution: uniform, low: -0.2, high: 0.2,
       relative: true}
    - {field: mismatch.com_offset, distribution: normal, std: 0.01}
    - {field: mismatch.tool_offset, distribution: uniform, low: -0.01, high: 0.01}
    - {field: mismatch.thrust_scale, distribution: uniform, low: -0.05, high: 0.05,
       relative: true}
    - {field: sensors.mocap.latency, distribution: uniform, low: 0.0, high: 0.01}
    # Rotor lag 20-60 ms (nominal 30): the range of motor + ESC time constants of
    # multirotors of this size.
    - {field: simulation.rotor_time_constant, distribution: uniform, low: -0.01, high: 0.03}
    # The wall 1 cm nearer or farther than measured (a tape measure or a mocap marker on
    # the wall): +-0.11 N of steady force at K = 11.2 N/m.
    - {field: wall.face_x, distribution: uniform, low: -0.01, high: 0.01}
    # Tip stiffness 1e4-3e4 N/m: Hertz for rubber of 5-20 MPa at these forces.
    - {field: wall.tip_stiffness, distribution: uniform, low: -0.5, high: 0.5, relative: true}
    # Tip relaxation time 1-10 ms (the pair: 3-12 ms with the wall's 2 ms): restitution from
    # about 0.65 (hard rubber) to about 0.2 (a softer, lossier tip).
    - {field: wall.tip_relaxation_time, distribution: uniform, low: -0.001, high: 0.008}
