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
  # Drake's typed distributions (pydrake.common.schema); each draws the field's value
  # itself (not an offset from the value above), and the controllers keep the nominal
  # robot section.
  mismatch:
    # The robot, as in diagrams/robustness.yaml (each range justified there): mass
    # +-10 %, inertia +-20 %, centre of mass 1 cm per axis, tool tip +-1 cm, thrust
    # coefficient +-5 %, mocap latency 0-10 ms.
    mass_scale: !Uniform {min: 0.9, max: 1.1}
    inertia_scale: !Uniform {min: 0.8, max: 1.2}
    com_offset: !GaussianVector {mean: [0.0, 0.0, 0.0], stddev: [0.01, 0.01, 0.01]}
    tool_offset: !UniformVector {min: [-0.01, -0.01, -0.01], max: [0.01, 0.01, 0.01]}
    thrust_scale: !Uniform {min: 0.95, max: 1.05}
  sensors:
    mocap:
      latency: !Uniform {min: 0.0, max: 0.01}
  simulation:
    # Rotor lag 20-60 ms (nominal 30): the range of motor + ESC time constants of
    # multirotors of this size.
    rotor_time_constant: !Uniform {min: 0.02, max: 0.06}
  wall:
    # The wall 1 cm nearer or farther than measured (nominal 0.45 m; a tape measure or a
    # mocap marker on the wall): +-0.11 N of steady force at K = 11.2 N/m.
    face_x: !Uniform {min: 0.44, max: 0.46}
    # Tip stiffness 1e4-3e4 N/m (nominal 2e4): Hertz for rubber of 5-20 MPa at these
    # forces.
    tip_stiffness: !Uniform {min: 1.0e4, max: 3.0e4}
    # Tip relaxation time 1-10 ms (nominal 2; the pair: 3-12 ms with the wall's 2 ms):
    # restitution from about 0.65 (hard rubber) to about 0.2 (a softer, lossier tip).
    tip_relaxation_time: !Uniform {min: 0.001, max: 0.010}
