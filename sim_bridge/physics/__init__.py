"""The true plant: rigid body, rotors, the paper's aerodynamic disturbance model, ground contact.

Everything here is pure: functions of (state, inputs, dt) with no I/O, clocks or sockets, in the
paper's frames (inertial North-West-Up, body Front-Left-Up).
"""
