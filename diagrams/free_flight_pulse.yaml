# Free-flight pulse (paper Sec. IV-A, Fig. 4): hover, then a 4 N force along -x_W on the
# tool tip from t = 5 s to t = 20 s.  Base impedance M = 2.8, D = K = 11.2 (critically
# damped, apparent mass = robot mass).  Swap the controller with --set 'controller: sota'.
name: free_flight_pulse
controller: pac
impedance:
  mass: [2.8, 2.8, 2.8]
  damping: [11.2, 11.2, 11.2]
  stiffness: [11.2, 11.2, 11.2]
external_force:
  enabled: true
  force: [-4.0, 0.0, 0.0]
  start: 5.0
  end: 20.0
estimation: ukf
simulation:
  duration: 25.0
