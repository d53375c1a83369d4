# Robustness under model mismatch: the free-flight pulse (paper Sec. IV-A, shortened to a
# 6 s push of 4 N along -x_W from t = 1 s) with the paper-like sensors, on a simulated
# robot that differs from the model both controllers use.  Run a study with
#   apc montecarlo diagrams/robustness.yaml --samples 100
# Each sample draws every parameter below (Drake RandomGenerator, seeded by random_seed and
# the sample index); PAC and SoTA then fly that same robot with the same sensor noise.
name: robustness
controller: pac
impedance:
  mass: [2.8, 2.8, 2.8]
  damping: [11.2, 11.2, 11.2]
  stiffness: [11.2, 11.2, 11.2]
external_force:
  enabled: true
  force: [-4.0, 0.0, 0.0]
  start: 1.0
  end: 7.0
estimation: ukf
simulation:
  duration: 8.0
uncertainty:
  # Drake's typed distributions (pydrake.common.schema); each draws the field's value
  # itself, and the controllers keep the nominal robot section.
  mismatch:
    # Mass within +-10 %: a different battery (the usual 4-6S packs of this class differ by
    # 100-300 g against 2.8 kg), cables, a scale's error.
    mass_scale: !Uniform {min: 0.9, max: 1.1}
    # Rotational inertia within +-20 % (one factor for all axes): CAD or pendulum
    # estimates of multirotor inertia are rarely better than 10-20 %.
    inertia_scale: !Uniform {min: 0.8, max: 1.2}
    # Centre of mass: 1 cm standard deviation per axis (battery placement, payload), so
    # offsets of 1-2 cm are common.
    com_offset: !GaussianVector {mean: [0.0, 0.0, 0.0], stddev: [0.01, 0.01, 0.01]}
    # Tool tip within +-1 cm per axis of where the controllers put it (mounting tolerance,
    # a bent or swapped tool).
    tool_offset: !UniformVector {min: [-0.01, -0.01, -0.01], max: [0.01, 0.01, 0.01]}
    # Thrust coefficient within +-5 %: battery voltage sag over a flight and propeller
    # wear change the thrust per commanded thrust by about that much.
    thrust_scale: !Uniform {min: 0.95, max: 1.05}
  sensors:
    mocap:
      # Motion-capture latency 0-10 ms (nominal 0): camera exposure, processing and the
      # link.
      latency: !Uniform {min: 0.0, max: 0.01}
