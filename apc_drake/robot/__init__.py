"""The robot interface: the station and the controller as two processes speaking LCM
(``apc station`` / ``apc controller``), and the live Meshcat session (``apc live``).
See docs/robot_interface.md."""
