# Hover check: rotors held at the hover thrusts, no controller, no force.
# The robot must stay put (see tests/test_plant.py).
name: hover
controller: none
simulation:
  duration: 5.0
